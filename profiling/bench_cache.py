"""Dense vs cached at Fast/Default/Slow on the `bench` config, side by side, one run.

Each speedup is compared with its Amdahl bound from the measured FFN share f of that phase:
prefill `1/((1−f)+f·r)` with r the fraction of VLM FFN rows actually recomputed (visual rows
at ρp plus every text row), denoise likewise with r = (anchors + other steps·ρn)/steps, and the
end-to-end bound from both phases' dense times. The weights are random (seeded): the action
errors say how the approximation behaves on this model, not on a trained policy. LeRobot's
PI05Pytorch, in the same precision, is timed in the same rounds: the dense model a user would
otherwise deploy (its weights are its own init; values do not change latency).
"""

from __future__ import annotations

import time

import torch

from profiling.bench_model import bench_inputs, ffn_shares
from profiling.timing import machine, median
from runtime.ratios import PRESETS, groups_for, top_count
from runtime.pi05.caches import CachedPi05, calibrate, compact_from_features, expert_contributions, reconstruct_entry
from runtime.caches import build_masks
from runtime.pi05.config import from_name
from runtime.pi05.model import Pi05


def perturbed(images: list[torch.Tensor], seed: int) -> list[torch.Tensor]:
    """The next call's view: an object-sized region changed, plus sensor noise everywhere."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for img in images:
        img = img.clone()
        _, _, H, W = img.shape
        y, x = H // 4, W // 3
        region = img[:, :, y : y + H // 3, x : x + W // 3]
        img[:, :, y : y + H // 3, x : x + W // 3] = (region + 0.5 * torch.randn(region.shape, generator=g)).clamp(-1, 1)
        out.append((img + 0.03 * torch.randn(img.shape, generator=g)).clamp(-1, 1))
    return out


def amdahl(f: float, r: float) -> float:
    return 1.0 / ((1.0 - f) + f * r)


def run(quick: bool = False, config: str = "bench", dtype: str = "float32") -> dict:
    cfg = from_name(config).replace(dtype=dtype)
    calls = 3 if quick else 7
    torch.manual_seed(0)
    model = Pi05.from_config(cfg, seed=0)
    images, img_masks, tokens, masks, noise = bench_inputs(cfg)
    ref_args = (images, img_masks, tokens, masks)
    cur_args = (perturbed(images, 1), img_masks, tokens, masks)

    with torch.inference_mode():
        prefix = model.prefill(*ref_args, want_feature=True)
        compact = compact_from_features(prefix.vit_feature, img_masks, tokens, masks, cfg.num_cameras)
        contrib = expert_contributions(model, prefix, noise)
    max_rho_n = max(r.rho_n for r in PRESETS.values())
    entry = reconstruct_entry(model, compact, build_masks(contrib, max_rho_n, groups_for(cfg.num_steps)), max_rho_n)
    shares = ffn_shares(model, cur_args, noise)
    f_p, f_d = shares["ffn_share_prefill"], shares["ffn_share_denoise"]

    from profiling.lerobot_ref import build_policy

    lerobot = build_policy(cfg, seed=None).model
    cached = CachedPi05(model)
    gather_ms = {name: cached.prepare(entry, r.rho_n) for name, r in PRESETS.items()}  # off the critical path

    out: dict = {}
    for attempt in range(1, MAX_ATTEMPTS + 1):
        out = _measure(cfg, cached, entry, cur_args, noise, lerobot, calls, f_p, f_d)
        out.update({"attempts": attempt, "machine": machine(), "dtype": dtype})
        over = [f"{name} {phase} {p[phase + '_speedup']:.2f}x > bound {p[phase + '_bound']:.2f}x"
                for name in PRESETS for phase in ("prefill", "denoise", "e2e") if (p := out[name])
                and p[phase + "_speedup"] > DISTURBED * p[phase + "_bound"]]
        out["disturbed"] = over
        if not over:
            break  # else: the run was disturbed (a speedup above its own bound); measure again
    for name, r in PRESETS.items():
        out[name]["gather_ms"] = gather_ms[name]
        out[name]["calibration"] = calibrate(model, r).as_dict()  # what serve --calibrate would decide here
    return out


MAX_ATTEMPTS = 3
DISTURBED = 1.05  # a speedup more than 5 % above its Amdahl bound means the machine was disturbed


def _measure(cfg, cached: CachedPi05, entry, cur_args, noise, lerobot, calls: int, f_p: float, f_d: float) -> dict:
    """One interleaved run of LeRobot dense, our dense and every preset → medians, speedups and bounds."""
    times: dict[str, dict[str, list[float]]] = {m: {"prefill": [], "denoise": [], "total": []} for m in ["dense", *PRESETS]}
    lerobot_ms: list[float] = []
    actions: dict[str, torch.Tensor] = {}
    stats = {}
    for i in range(calls + 1):  # interleaved, first round is warm-up
        t = time.perf_counter()
        with torch.inference_mode():
            lerobot.sample_actions(*cur_args, noise=noise.clone())
        if i:
            lerobot_ms.append(1e3 * (time.perf_counter() - t))
        for method in times:
            a, st = cached.run(cur_args, None if method == "dense" else entry,
                               PRESETS.get(method, PRESETS["default"]), noise)
            actions[method], stats[method] = a, st
            if i:
                times[method]["prefill"].append(st.prefill_ms)
                times[method]["denoise"].append(st.denoise_ms)
                times[method]["total"].append(st.prefill_ms + st.denoise_ms)
    med = {m: {k: median(v) for k, v in d.items()} for m, d in times.items()}
    dense = med["dense"]
    text_rows = stats["dense"].rows_recomputed[0] - cfg.num_visual_tokens
    anchors = len(groups_for(cfg.num_steps))
    out: dict = {"config": cfg.name, "calls": calls, "dense_prefill_ms": dense["prefill"],
                 "dense_denoise_ms": dense["denoise"], "dense_ms": dense["total"],
                 "ffn_share_prefill": f_p, "ffn_share_denoise": f_d, "lerobot_ms": median(lerobot_ms)}
    ref = actions["dense"]
    for name, r in PRESETS.items():
        rows = stats[name].rows_recomputed
        r_p = sum(rows) / (len(rows) * (cfg.num_visual_tokens + text_rows))
        k = top_count(r.rho_n, cfg.expert.mlp_dim)
        r_d = (anchors + (cfg.num_steps - anchors) * k / cfg.expert.mlp_dim) / cfg.num_steps
        pb, db = amdahl(f_p, r_p), amdahl(f_d, r_d)
        e2e_bound = dense["total"] / (dense["prefill"] / pb + dense["denoise"] / db)
        m = med[name]
        out[name] = {
            "rho_p": r.rho_p, "rho_n": r.rho_n, "prefill_ms": m["prefill"], "denoise_ms": m["denoise"],
            "e2e_ms": m["total"], "prefill_speedup": dense["prefill"] / m["prefill"], "prefill_bound": pb,
            "denoise_speedup": dense["denoise"] / m["denoise"], "denoise_bound": db,
            "e2e_speedup": dense["total"] / m["total"], "e2e_bound": e2e_bound,
            "prefill_frac_of_bound": dense["prefill"] / m["prefill"] / pb,
            "denoise_frac_of_bound": dense["denoise"] / m["denoise"] / db,
            "rows_fraction": r_p, "neuron_fraction": k / cfg.expert.mlp_dim,
            "action_rel_l2": ((actions[name] - ref).norm() / ref.norm()).item(),
            "speedup_vs_lerobot": median(lerobot_ms) / m["total"],
        }
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    rows = [("dense ms (prefill / denoise / total)",
             f"{r['dense_prefill_ms']:.0f} / {r['dense_denoise_ms']:.0f} / {r['dense_ms']:.0f}", f"LeRobot {r['lerobot_ms']:.0f}"),
            ("FFN share (prefill / denoise)", f"{100 * r['ffn_share_prefill']:.1f} % / {100 * r['ffn_share_denoise']:.1f} %", "")]
    for name in PRESETS:
        p = r[name]
        rows += [
            (f"{name}: prefill speedup (bound)", f"{p['prefill_speedup']:.2f}x", f"{p['prefill_bound']:.2f}x"),
            (f"{name}: denoise speedup (bound)", f"{p['denoise_speedup']:.2f}x", f"{p['denoise_bound']:.2f}x"),
            (f"{name}: end-to-end speedup (bound)", f"{p['e2e_speedup']:.2f}x", f"{p['e2e_bound']:.2f}x"),
            (f"{name}: calibration (context, action)", ", ".join(
                "on" if p["calibration"][c]["on"] else "OFF" for c in ("context", "action")), ""),
            (f"{name}: action rel. L2 error", f"{p['action_rel_l2']:.4f}", ""),
            (f"{name}: speedup over LeRobot dense", f"{p['speedup_vs_lerobot']:.2f}x", ""),
        ]
    if r.get("disturbed"):
        rows.append(("DISTURBED (speedup above its bound)", f"after {r['attempts']} runs", "; ".join(r["disturbed"])[:120]))
    return rows
