"""π0.5 at full depth: `python -m profiling.bench depth [--dtype D]`.

The `pi05` config (18 + 18 Gemma layers, 27 SigLIP layers; random weights, seeded) runs one dense
call and one Default call (a reference entry built from the same scene first, the current call's
views perturbed as in `bench cache`), timed once each after one untimed call of each, with the
process's peak RSS. `bench` keeps 2 layers per tower and skips the last layer's FFN, which weighs the
skip heavily; this shows the ratio at the real depth. About 7 GB in bf16, 13 GB in fp32.
"""

from __future__ import annotations

import resource
import time

import torch

from profiling.bench_cache import perturbed
from profiling.bench_model import bench_inputs
from profiling.timing import machine
from runtime.ratios import PRESETS, groups_for
from runtime.pi05.caches import CachedPi05, compact_from_features, expert_contributions, reconstruct_entry
from runtime.caches import build_masks
from runtime.pi05.config import from_name
from runtime.pi05.model import Pi05


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / (1 << 20)  # Linux: KiB


def rss_gb() -> float:
    """Resident set now (Linux), in GiB; the peak includes the fp32 random init before a bf16 cast."""
    with open("/proc/self/status") as f:
        kib = next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))
    return kib / (1 << 20)


def run(quick: bool = False, config: str = "pi05", dtype: str = "float32") -> dict:
    cfg = from_name(config).replace(dtype=dtype)
    t = time.perf_counter()
    model = Pi05.from_config(cfg, seed=0)
    build_s = time.perf_counter() - t
    rss_model, rss_model_now = peak_rss_gb(), rss_gb()
    images, img_masks, tokens, masks, noise = bench_inputs(cfg)
    ref_args = (images, img_masks, tokens, masks)
    cur_args = (perturbed(images, 1), img_masks, tokens, masks)
    r = PRESETS["default"]
    t = time.perf_counter()
    with torch.inference_mode():
        prefix = model.prefill(*ref_args, want_feature=True)
        compact = compact_from_features(prefix.vit_feature, img_masks, tokens, masks, cfg.num_cameras)
        contrib = expert_contributions(model, prefix, noise)
    del prefix
    entry = reconstruct_entry(model, compact, build_masks(contrib, r.rho_n, groups_for(cfg.num_steps)), r.rho_n)
    entry_s = time.perf_counter() - t
    cached = CachedPi05(model)
    gather_ms = cached.prepare(entry, r.rho_n)
    out = {"config": cfg.name, "dtype": dtype, "model_build_s": build_s, "entry_build_s": entry_s,
           "entry_bytes": entry.nbytes(), "gather_ms": gather_ms, "rss_after_model_gb": rss_model,
           "rss_model_resident_gb": rss_model_now}
    rounds = 1 if quick else 2  # the first is untimed (warm-up)
    for i in range(rounds):
        dense_a, dense = cached.run(cur_args, None, None, noise)
        default_a, default = cached.run(cur_args, entry, r, noise)
    out.update({"dense_prefill_ms": dense.prefill_ms, "dense_denoise_ms": dense.denoise_ms, "dense_ms": dense.total_ms,
                "default_prefill_ms": default.prefill_ms, "default_denoise_ms": default.denoise_ms,
                "default_ms": default.total_ms, "warm": rounds > 1,
                "prefill_speedup": dense.prefill_ms / default.prefill_ms,
                "denoise_speedup": dense.denoise_ms / default.denoise_ms,
                "e2e_speedup": dense.total_ms / default.total_ms,
                "action_rel_l2": ((default_a - dense_a).norm() / dense_a.norm()).item(),
                "peak_rss_gb": peak_rss_gb(), "rss_after_calls_gb": rss_gb(), "machine": machine()})
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    return [("prefill ms (Default / dense)", f"{r['default_prefill_ms']:.0f}", f"{r['dense_prefill_ms']:.0f}"),
            ("denoise ms (Default / dense)", f"{r['default_denoise_ms']:.0f}", f"{r['dense_denoise_ms']:.0f}"),
            ("call ms (Default / dense)", f"{r['default_ms']:.0f}", f"{r['dense_ms']:.0f}"),
            ("end-to-end speedup", f"{r['e2e_speedup']:.2f}x", ""),
            ("RSS: peak / resident after the calls", f"{r['peak_rss_gb']:.1f} / {r['rss_after_calls_gb']:.1f} GB",
             f"model alone {r['rss_model_resident_gb']:.1f} GB"),
            ("entry", f"{r['entry_bytes'] / 1e6:.0f} MB", f"built in {r['entry_build_s']:.0f} s")]
