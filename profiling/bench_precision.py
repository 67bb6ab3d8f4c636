"""float32 against bfloat16 on this machine, side by side in one run: what `--dtype auto` decides.

Two measurements, interleaved so drift in machine load hits every arm alike:
* one VLM-FFN-shaped GEMM ([968 × 2048] by [2048 × 16384]) through `F.linear` (what the model
  calls) and through `torch.matmul`, in each precision;
* dense `bench` calls of our model and of LeRobot's PI05Pytorch (same weights: ours is loaded
  from LeRobot's state dict), each in float32 and in bfloat16 (LeRobot casts itself from its
  config's dtype). The actions' gaps say how far bf16 moves each model and how far the two
  models' bf16 runs are apart.
"""

from __future__ import annotations

import time

import torch
import torch.nn.functional as F

from profiling.bench_model import bench_inputs, ours_from_lerobot
from profiling.timing import machine, median
from runtime.pi05.config import from_name
from runtime.precision import resolve


def gemm_ms(rows: int, width: int, mlp: int, reps: int) -> dict[str, float]:
    g = torch.Generator().manual_seed(0)
    x32, w32 = torch.randn(rows, width, generator=g), torch.randn(mlp, width, generator=g) / width ** 0.5
    arms = {"linear_float32": lambda: F.linear(x32, w32)}
    x16, w16 = x32.bfloat16(), w32.bfloat16()
    arms["linear_bfloat16"] = lambda: F.linear(x16, w16)
    times: dict[str, list[float]] = {k: [] for k in arms}
    for i in range(reps + 1):
        for name, f in arms.items():
            t = time.perf_counter()
            f()
            if i:
                times[name].append(1e3 * (time.perf_counter() - t))
    out = {k: median(v) for k, v in times.items()}
    # torch.matmul in bf16 takes a far slower path than F.linear on CPUs without native bf16: one rep, small.
    xs, ws = x16[:128, :].contiguous(), w16[:2048, :].t().contiguous()
    t = time.perf_counter()
    xs @ ws
    out["matmul_bfloat16_128x2048x2048"] = 1e3 * (time.perf_counter() - t)
    t = time.perf_counter()
    xs.float() @ ws.float()
    out["matmul_float32_128x2048x2048"] = 1e3 * (time.perf_counter() - t)
    return out


def run(quick: bool = False, config: str = "bench") -> dict:
    from profiling.lerobot_ref import build_policy

    calls = 2 if quick else 4
    base = from_name(config)
    models = {}
    for dtype in ("float32", "bfloat16"):
        cfg = base.replace(dtype=dtype)
        torch.manual_seed(0)  # the same initial weights in both precisions
        policy = build_policy(cfg, seed=None)  # LeRobot's own init, cast by LeRobot to `dtype`
        models[f"lerobot_{dtype}"] = policy.model
        models[f"ours_{dtype}"] = ours_from_lerobot(policy, cfg)
    images, img_masks, tokens, masks, noise = bench_inputs(base)
    args = (images, img_masks, tokens, masks)
    times: dict[str, list[float]] = {k: [] for k in models}
    actions: dict[str, torch.Tensor] = {}
    with torch.inference_mode():
        for i in range(calls + 1):  # first round is warm-up
            for name, m in models.items():
                t = time.perf_counter()
                actions[name] = m.sample_actions(*args, noise=noise.clone()).float()
                if i:
                    times[name].append(1e3 * (time.perf_counter() - t))
    ms = {k: median(v) for k, v in times.items()}
    gap = lambda a, b: (actions[a] - actions[b]).abs().max().item()  # noqa: E731
    auto = resolve("auto")
    return {
        "config": base.name, "calls": calls, **{f"{k}_ms": v for k, v in ms.items()},
        "ours_bf16_speedup_over_fp32": ms["ours_float32"] / ms["ours_bfloat16"],
        "lerobot_bf16_speedup_over_fp32": ms["lerobot_float32"] / ms["lerobot_bfloat16"],
        "ours_bf16_vs_lerobot_bf16": ms["lerobot_bfloat16"] / ms["ours_bfloat16"],
        "ours_fp32_vs_lerobot_bf16": ms["lerobot_bfloat16"] / ms["ours_float32"],
        "actions_gap_ours_fp32_bf16": gap("ours_float32", "ours_bfloat16"),
        "actions_gap_lerobot_fp32_bf16": gap("lerobot_float32", "lerobot_bfloat16"),
        "actions_gap_ours_vs_lerobot_bf16": gap("ours_bfloat16", "lerobot_bfloat16"),
        "actions_gap_ours_vs_lerobot_fp32": gap("ours_float32", "lerobot_float32"),
        "gemm_ms": gemm_ms(968, base.vlm.width, base.vlm.mlp_dim, 2 if quick else 3),
        "auto_picks": auto.dtype, "auto_reason": auto.reason, "machine": machine(),
        "dtype": "float32 and bfloat16", "dtype_reason": "this benchmark runs both",
    }


def table(r: dict) -> list[tuple[str, str, str]]:
    g = r["gemm_ms"]
    return [
        ("GEMM 968×2048×16384, F.linear fp32 / bf16 ms", f"{g['linear_float32']:.0f} / {g['linear_bfloat16']:.0f}", ""),
        ("dense call, ours fp32 / bf16 ms", f"{r['ours_float32_ms']:.0f} / {r['ours_bfloat16_ms']:.0f}",
         f"{r['ours_bf16_speedup_over_fp32']:.2f}x"),
        ("dense call, LeRobot fp32 / bf16 ms", f"{r['lerobot_float32_ms']:.0f} / {r['lerobot_bfloat16_ms']:.0f}",
         f"{r['lerobot_bf16_speedup_over_fp32']:.2f}x"),
        ("ours fp32 vs LeRobot bf16", f"{r['ours_fp32_vs_lerobot_bf16']:.2f}x", ""),
        ("actions: ours bf16 vs LeRobot bf16 (abs)", f"{r['actions_gap_ours_vs_lerobot_bf16']:.4f}",
         f"LeRobot's own fp32-bf16 gap {r['actions_gap_lerobot_fp32_bf16']:.4f}"),
        ("--dtype auto picks", r["auto_picks"], r["auto_reason"]),
    ]
