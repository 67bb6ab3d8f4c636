"""GR00T N1.6's dense call: `python -m profiling.bench groot [--config groot_bench|groot_n16] [--quick] [--json]`.

Random weights (seeded), two square views of 18 × 18 patches (252² at patch 14; 81 tokens each after the 2 × 2
unshuffle) in a 40-token prompt, one
embodiment. Times, interleaved and median over the calls: the vision tower with its connector, the language model's
prefill, the action head's 4 steps with the VLM tokens' cross-attention keys and values hoisted (computed once per
call) and without (every step), and within the head the share of the DiT FFNs (what the Action Cache can reach).
At `groot_bench` (few layers of each part) the per-layer times also give an estimate at the released depths.

Then the Action Cache on the DiT FFNs at each preset's ρn (Fast 0.25, Default 0.5, Slow 0.75): masks from a dense
replay of a reference call (other noise, the VLM tokens a little moved), the head interleaved with the dense head;
the bound is Amdahl's from the measured FFN share with the FFN work the masks leave (anchors 0 and 2 dense).

Then the Context Cache on the Qwen3 FFNs at each preset's ρp: its reference entry from a prefill of the same prompt
with the images a little moved; the language model interleaved with the dense one; the bound from the measured FFN
share of the language model with the rows the cache leaves (⌈ρp·P⌉ image rows and every text row). Each preset's
whole call, composed from the parts' medians (the vision tower dense, the language model and the head at their
measured speedups) against the dense call: `<preset>.e2e_speedup`, and its bound from the parts' bounds.
"""

from __future__ import annotations

import time

import torch

from profiling.bench_cache import amdahl
from profiling.timing import ModuleTimer, machine, median
from runtime.groot.config import groot_config
from runtime.ratios import PRESETS, groups_for, top_count
from runtime.groot.model import GrootN16

VIEWS, GRID, TEXT = 2, 9, 40  # per view GRID² tokens after the unshuffle


def bench_inputs(cfg, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    per_view, side = GRID ** 2, GRID * cfg.unshuffle * cfg.patch_size
    ids = torch.randint(0, cfg.vocab_size - 1, (1, TEXT + VIEWS * per_view), generator=g)
    ids[0, 4:4 + VIEWS * per_view] = cfg.vocab_size - 1  # the image placeholders, after a short system prefix
    images = torch.randn(VIEWS, 3, side, side, generator=g)
    state = torch.randn(1, 1, cfg.max_state_dim, generator=g)
    noise = torch.randn(1, cfg.action_horizon, cfg.max_action_dim, generator=g)
    return ids, torch.ones_like(ids, dtype=torch.bool), images, state, torch.tensor([0]), noise


def run(quick: bool = False, config: str = "groot_bench", dtype: str = "float32") -> dict:
    cfg = groot_config(config).replace(dtype=dtype)
    model = GrootN16.from_config(cfg, seed=0)
    ids, mask, images, state, emb, noise = bench_inputs(cfg)
    bb, head = model.backbone, model.action_head
    calls = 2 if quick else 5
    times: dict[str, list[float]] = {k: [] for k in ("vision", "llm", "denoise", "denoise_every_step")}
    ffn_ms: list[float] = []
    with torch.inference_mode():
        for i in range(calls + 1):  # the first round warms up
            t = time.perf_counter()
            tokens = bb.image_tokens(images)
            t1 = time.perf_counter()
            embeds = bb.language_model.embed_tokens(ids).masked_scatter((ids == bb.image_token_index)[..., None],
                                                                        tokens.reshape(-1, tokens.shape[-1]))
            feats = bb.language_model(embeds, mask)
            t2 = time.perf_counter()
            timer = ModuleTimer()
            with timer.track({"ffn": [b.ff for b in head.model.transformer_blocks]}):
                a = head.get_action(feats, ids == bb.image_token_index, mask, state, emb, noise)
            t3 = time.perf_counter()
            b = head.get_action(feats, ids == bb.image_token_index, mask, state, emb, noise, hoist=False)
            t4 = time.perf_counter()
            if i:
                for k, v in zip(times, (t1 - t, t2 - t1, t3 - t2, t4 - t3)):
                    times[k].append(1e3 * v)
                ffn_ms.append(timer.totals["ffn"])
    med = {k: median(v) for k, v in times.items()}
    prefill = med["vision"] + med["llm"]
    total = prefill + med["denoise"]
    out = {"config": cfg.name, "calls": calls, "tokens": int(ids.shape[1]), "image_tokens": int((ids == bb.image_token_index).sum()),
           "params_m": sum(p.numel() for p in model.parameters()) / 1e6,
           "vision_ms": med["vision"], "llm_ms": med["llm"], "prefill_ms": prefill, "denoise_ms": med["denoise"],
           "denoise_every_step_ms": med["denoise_every_step"], "call_ms": total,
           "denoise_share": med["denoise"] / total, "ffn_share_denoise": median(ffn_ms) / med["denoise"],
           "hoist_speedup": med["denoise_every_step"] / med["denoise"], "hoist_identical": bool(torch.equal(a, b)),
           "machine": machine()}
    n16 = groot_config("groot_n16")
    if cfg.name != n16.name:  # per layer of each part, scaled to the released depths (the rest is small)
        vision, llm = med["vision"] * n16.vit_layers / cfg.vit_layers, med["llm"] * n16.llm_layers / cfg.llm_layers
        denoise = med["denoise"] * n16.num_layers / cfg.num_layers
        out["n16_estimate"] = {"vision_ms": vision, "llm_ms": llm, "denoise_ms": denoise,
                               "denoise_share": denoise / (vision + llm + denoise)}
    out["action_cache"] = _action_cache(head, (feats, ids == bb.image_token_index, mask, state, emb, noise), calls,
                                        out["ffn_share_denoise"])
    out["context_cache"] = _context_cache(bb, (ids, mask, images), calls)
    for m in PRESETS:  # the whole call: vision dense, the language model and the head cached
        a, c = out["action_cache"][m], out["context_cache"][m]
        call_ms = med["vision"] + med["llm"] / c["llm_speedup"] + med["denoise"] / a["denoise_speedup"]
        bound_ms = med["vision"] + med["llm"] / c["llm_bound"] + med["denoise"] / a["denoise_bound"]
        out[m] = {"rho_p": c["rho_p"], "rho_n": a["rho_n"], "e2e_speedup": total / call_ms, "e2e_bound": total / bound_ms,
                  "denoise_speedup": a["denoise_speedup"], "denoise_bound": a["denoise_bound"],
                  "prefill_speedup": prefill / (med["vision"] + med["llm"] / c["llm_speedup"]),
                  "prefill_bound": prefill / (med["vision"] + med["llm"] / c["llm_bound"])}
    return out


def _action_cache(head, call, calls: int, ffn_share: float) -> dict:
    from runtime.groot.caches import CachedGrootHead

    cached = CachedGrootHead(head)
    feats, *rest, noise = call
    g = torch.Generator().manual_seed(1)
    ref = (feats + 0.05 * feats.std() * torch.randn(feats.shape, generator=g), *rest,
           torch.randn(noise.shape, generator=g))
    with torch.inference_mode():
        entry = cached.reference(*ref, rho_n=max(r.rho_n for r in PRESETS.values()))
        for r in PRESETS.values():
            cached.prepare(entry, r.rho_n)
        times: dict[str, list[float]] = {m: [] for m in ("dense", *PRESETS)}
        actions = {}
        for i in range(calls + 1):
            for m in times:
                t = time.perf_counter()
                actions[m], _ = cached.get_action(*call, entry=None if m == "dense" else entry,
                                                  rho_n=PRESETS[m].rho_n if m in PRESETS else 1.0)
                if i:
                    times[m].append(1e3 * (time.perf_counter() - t))
    T = head.cfg.num_inference_timesteps
    anchors = len(groups_for(T))
    dense = median(times["dense"])
    out: dict = {"dense_denoise_ms": dense}
    for m, r in PRESETS.items():
        work = (anchors + (T - anchors) * r.rho_n) / T
        ms = median(times[m])
        ref_a = actions["dense"]
        out[m] = {"rho_n": r.rho_n, "denoise_ms": ms, "denoise_speedup": dense / ms, "denoise_bound": amdahl(ffn_share, work),
                  "action_rel_l2": ((actions[m] - ref_a).norm() / ref_a.norm()).item()}
    return out


def _context_cache(bb, call, calls: int) -> dict:
    """The language model's prefill, dense and at each preset's ρp, interleaved (the same embeddings for all)."""
    from runtime.groot.caches import CachedGrootBackbone

    cached = CachedGrootBackbone(bb)
    ids, mask, images = call
    g = torch.Generator().manual_seed(2)
    entry = cached.reference(ids, mask, images + 0.05 * images.std() * torch.randn(images.shape, generator=g))
    with torch.inference_mode():
        embeds, image_mask = bb.embed(ids, images)
    P, N = int(image_mask.sum()), int(ids.shape[1])
    times: dict[str, list[float]] = {m: [] for m in ("dense", *PRESETS)}
    ffn_ms, feats = [], {}
    with torch.inference_mode():
        for i in range(calls + 1):  # the first round warms up
            for m in times:
                timer = ModuleTimer()
                with timer.track({"ffn": [w.inner for w in cached.wrappers]} if m == "dense" else {}):
                    t = time.perf_counter()
                    feats[m], _ = cached.language(embeds, mask, image_mask, None if m == "dense" else entry,
                                                  PRESETS[m].rho_p if m in PRESETS else 1.0)
                    dt = 1e3 * (time.perf_counter() - t)
                if i:
                    times[m].append(dt)
                    if m == "dense":
                        ffn_ms.append(timer.totals["ffn"])
    dense = median(times["dense"])
    f = median(ffn_ms) / dense
    out: dict = {"dense_llm_ms": dense, "ffn_share_llm": f, "image_rows": P, "rows": N}
    for m, r in PRESETS.items():
        ms = median(times[m])
        out[m] = {"rho_p": r.rho_p, "llm_ms": ms, "llm_speedup": dense / ms,
                  "llm_bound": amdahl(f, (top_count(r.rho_p, P) + N - P) / N),
                  "feature_rel_l2": ((feats[m] - feats["dense"]).norm() / feats["dense"].norm()).item()}
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    rows = [("tokens (image tokens)", f"{r['tokens']} ({r['image_tokens']})", ""),
            ("vision + connector / language model ms", f"{r['vision_ms']:.0f} / {r['llm_ms']:.0f}", ""),
            ("denoise (4 steps) ms: hoisted / every step", f"{r['denoise_ms']:.0f} / {r['denoise_every_step_ms']:.0f}",
             f"{r['hoist_speedup']:.2f}x, identical {r['hoist_identical']}"),
            ("denoise share of the call / FFN share of denoise",
             f"{100 * r['denoise_share']:.1f} % / {100 * r['ffn_share_denoise']:.1f} %", "")]
    for m, p in r["action_cache"].items():
        if isinstance(p, dict):
            rows.append((f"Action Cache {m} (ρn {p['rho_n']}): head speedup (bound)", f"{p['denoise_speedup']:.2f}x",
                         f"{p['denoise_bound']:.2f}x, rel. L2 {p['action_rel_l2']:.3f}"))
    c = r["context_cache"]
    rows.append(("language model ms / FFN share", f"{c['dense_llm_ms']:.0f} / {100 * c['ffn_share_llm']:.1f} %",
                 f"{c['image_rows']} of {c['rows']} rows are image rows"))
    for m in PRESETS:
        p = c[m]
        rows.append((f"Context Cache {m} (ρp {p['rho_p']}): LLM speedup (bound)", f"{p['llm_speedup']:.2f}x",
                     f"{p['llm_bound']:.2f}x, feature rel. L2 {p['feature_rel_l2']:.2g}"))
        e = r[m]
        rows.append((f"{m}: whole call speedup (bound)", f"{e['e2e_speedup']:.2f}x", f"{e['e2e_bound']:.2f}x"))
    if "n16_estimate" in r:
        e = r["n16_estimate"]
        rows.append(("n16 estimate: vision / LLM / denoise ms",
                     f"{e['vision_ms']:.0f} / {e['llm_ms']:.0f} / {e['denoise_ms']:.0f}", f"denoise {100 * e['denoise_share']:.1f} %"))
    return rows
