"""Dense latency, ours vs LeRobot's PI05Pytorch, same weights, same process, same inputs.

Both models hold the same tensors (ours is loaded from LeRobot's state dict through the
production key table), so the benchmark also checks that they agree on the actions.
"""

from __future__ import annotations

import time

import torch

from profiling.timing import ModuleTimer, machine, median
from runtime.pi05.config import Pi05Config, from_name


def bench_inputs(cfg: Pi05Config, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    s = cfg.vision.image_size
    images = [torch.rand(1, 3, s, s, generator=g) * 2 - 1 for _ in range(cfg.num_cameras)]
    img_masks = [torch.ones(1, dtype=torch.bool) for _ in images]
    tokens = torch.randint(0, cfg.vocab_size, (1, cfg.tokenizer_max_length), generator=g)
    masks = torch.ones(1, cfg.tokenizer_max_length, dtype=torch.bool)
    masks[:, int(0.6 * cfg.tokenizer_max_length):] = False  # a realistic padded prompt
    noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=g)
    return images, img_masks, tokens, masks, noise


def ours_from_lerobot(policy, cfg: Pi05Config):
    from runtime.pi05.checkpoint import map_state_dict
    from runtime.pi05.model import Pi05

    weights = map_state_dict(policy.state_dict(), cfg, "<lerobot policy in memory>")
    with torch.device("meta"):
        model = Pi05(cfg)
    model.load_state_dict(weights, strict=True, assign=True)
    return model.eval()


def ffn_shares(model, args, noise) -> dict[str, float]:
    """Measured share of each phase spent in its FFNs (and the ViT's share of the prefill)."""
    timer = ModuleTimer()
    mods = {"vlm_ffn": [l.ffn for l in model.vlm_layers], "expert_ffn": [l.ffn for l in model.expert_layers],
            "vision": [model.vision]}
    with torch.inference_mode(), timer.track(mods):
        t0 = time.perf_counter()
        prefix = model.prefill(*args)
        t1 = time.perf_counter()
        model.denoise(prefix, noise)
        t2 = time.perf_counter()
    pre, den = 1e3 * (t1 - t0), 1e3 * (t2 - t1)
    return {"ffn_share_prefill": timer.totals["vlm_ffn"] / pre, "ffn_share_denoise": timer.totals["expert_ffn"] / den,
            "vision_share_prefill": timer.totals["vision"] / pre,
            "ffn_share_vlm_only": timer.totals["vlm_ffn"] / (pre - timer.totals["vision"])}


def run(quick: bool = False, config: str = "bench", dtype: str = "float32") -> dict:
    """Ours against LeRobot's PI05Pytorch, both in `dtype` (LeRobot casts itself from its config's dtype)."""
    from profiling.lerobot_ref import build_policy

    cfg = from_name(config).replace(dtype=dtype)
    calls = 5 if quick else 10
    torch.manual_seed(0)
    policy = build_policy(cfg, seed=None)  # LeRobot's own init; values do not change latency
    theirs = policy.model
    ours = ours_from_lerobot(policy, cfg)
    images, img_masks, tokens, masks, noise = bench_inputs(cfg)
    args = (images, img_masks, tokens, masks)

    with torch.inference_mode():
        a_ours = ours.sample_actions(*args, noise=noise.clone())
        a_theirs = theirs.sample_actions(*args, noise=noise.clone())
    max_abs_diff = (a_ours - a_theirs).abs().max().item()

    # LeRobot: total per call, and the denoise part by timing its denoise_step.
    den_times: list[float] = []
    inner = theirs.denoise_step

    def timed_denoise_step(*a, **k):
        t = time.perf_counter()
        out = inner(*a, **k)
        den_times.append(1e3 * (time.perf_counter() - t))
        return out

    theirs.denoise_step = timed_denoise_step
    results = {}
    with torch.inference_mode():
        # Interleave the two so drift in machine load hits both alike.
        lr_total, lr_den, our_pre, our_den, our_total = [], [], [], [], []
        for i in range(calls + 1):
            den_times.clear()
            t = time.perf_counter()
            theirs.sample_actions(*args, noise=noise.clone())
            lr_t = 1e3 * (time.perf_counter() - t)
            t = time.perf_counter()
            prefix = ours.prefill(*args)
            t1 = time.perf_counter()
            ours.denoise(prefix, noise.clone())
            t2 = time.perf_counter()
            if i == 0:
                continue  # warm-up
            lr_total.append(lr_t)
            lr_den.append(sum(den_times))
            our_pre.append(1e3 * (t1 - t))
            our_den.append(1e3 * (t2 - t1))
            our_total.append(1e3 * (t2 - t))
    theirs.denoise_step = inner
    results.update({
        "config": cfg.name, "calls": calls, "dtype": dtype,
        "ours_ms": median(our_total), "ours_prefill_ms": median(our_pre), "ours_denoise_ms": median(our_den),
        "lerobot_ms": median(lr_total), "lerobot_denoise_ms": median(lr_den),
        "lerobot_prefill_ms": median([t - d for t, d in zip(lr_total, lr_den)]),
    })
    results["speedup_vs_lerobot"] = results["lerobot_ms"] / results["ours_ms"]
    results["speedup_prefill"] = results["lerobot_prefill_ms"] / results["ours_prefill_ms"]
    results["speedup_denoise"] = results["lerobot_denoise_ms"] / results["ours_denoise_ms"]
    results.update(ffn_shares(ours, args, noise))
    results["actions_max_abs_diff"] = max_abs_diff
    results["machine"] = machine()
    return results


def table(r: dict) -> list[tuple[str, str, str]]:
    return [
        ("prefill ms", f"{r['ours_prefill_ms']:.1f}", f"{r['lerobot_prefill_ms']:.1f}"),
        ("denoise ms", f"{r['ours_denoise_ms']:.1f}", f"{r['lerobot_denoise_ms']:.1f}"),
        ("total ms", f"{r['ours_ms']:.1f}", f"{r['lerobot_ms']:.1f}"),
        ("speedup vs LeRobot", f"{r['speedup_vs_lerobot']:.2f}x", ""),
        ("VLM FFN share of prefill", f"{100 * r['ffn_share_prefill']:.1f} %", ""),
        ("expert FFN share of denoise", f"{100 * r['ffn_share_denoise']:.1f} %", ""),
        ("max |Δaction| ours vs LeRobot", f"{r['actions_max_abs_diff']:.2e}", ""),
    ]
