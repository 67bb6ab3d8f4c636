"""X-VLA benchmarks: `python -m profiling.bench model|cache --config xvla_bench`.

* model: our dense X-VLA against LeRobot's XVLAPolicy (the same weights, loaded into ours),
  interleaved; and against `torch.compile` of LeRobot's per-step transformer (the paper's
  X-VLA baseline), where compile works on this machine.
* cache: dense vs Fast/Default/Slow with both caches in the denoising loop. The denoise bound
  is Amdahl's `1/((1−f)+f·r)` with f the measured block-FFN share of the dense loop and r the
  fraction of FFN row·neuron work still done: context rows at ρp, soft prompts in full, action
  rows in full at the anchors and at ρn elsewhere. End to end adds Florence-2, which the caches
  leave alone. Weights are random (seeded): action errors describe this model, not a policy.

"prefill" in the JSON keys is X-VLA's once-per-call Florence-2 encode, for the same keys as π0.5's.
"""

from __future__ import annotations

import time

import torch

from profiling.bench_cache import DISTURBED, MAX_ATTEMPTS, amdahl, perturbed
from profiling.timing import ModuleTimer, machine, median
from runtime.ratios import PRESETS, groups_for, top_count
from runtime.xvla.model import XVLA
from runtime.xvla.config import xvla_config


def bench_inputs(cfg, seed: int = 0):
    """A batch-1 call: every view present, random prompt ids, one domain, a proprio vector."""
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    ids = torch.randint(0, cfg.florence["vocab_size"], (1, cfg.tokenizer_max_length), generator=g)
    images = torch.rand(1, cfg.num_image_views, 3, s, s, generator=g) * 2 - 1
    mask = torch.ones(1, cfg.num_image_views, dtype=torch.bool)
    return ids, images, mask, torch.tensor([1]), torch.randn(1, cfg.max_state_dim, generator=g)


def moved(images: torch.Tensor, seed: int) -> torch.Tensor:
    """The next call's views [1, V, 3, H, W]: bench_cache's perturbation applied view by view."""
    return torch.stack(perturbed(list(images.unbind(1)), seed), dim=1)


def ffn_share(model: XVLA, ctx, proprio, domain, noise) -> float:
    """Measured share of the dense denoising loop spent in the block FFNs."""
    timer = ModuleTimer()
    with torch.inference_mode(), timer.track({"ffn": [b.mlp for b in model.transformer.blocks]}):
        t = time.perf_counter()
        model.denoise(ctx, proprio, domain, noise)
        total = 1e3 * (time.perf_counter() - t)
    return timer.totals["ffn"] / total


def run(quick: bool = False, config: str = "xvla_bench", dtype: str = "float32", kind: str = "model",
        compile: bool = True) -> dict:
    """`kind` "model" or "cache"; `compile` False skips the torch.compile baseline (its build takes
    tens of seconds)."""
    cfg = xvla_config(config).replace(dtype=dtype)
    calls = 3 if quick else 7
    out = _model(cfg, calls, compile) if kind == "model" else _cache(cfg, calls)
    out.update({"kind": kind, "config": cfg.name, "dtype": dtype, "machine": machine()})
    return out


def _lerobot_pair(cfg):
    """LeRobot's XVLAPolicy (its own init; values do not change latency) and ours with its weights."""
    from profiling.lerobot_ref import build_xvla_policy

    policy = build_xvla_policy(cfg, seed=None)
    ours = XVLA(cfg)
    ours.load_state_dict({k.removeprefix("model."): v for k, v in policy.state_dict().items()}, strict=True)
    return policy.model, ours.to_precision(cfg.dtype).eval()


def _timed_ours(model, inputs, steps: int) -> tuple[float, float]:
    """(encode ms, denoise ms) of one dense call of our model."""
    ids, images, mask, domain, proprio = inputs
    t = time.perf_counter()
    ctx = model.encode(ids, images, mask)
    t1 = time.perf_counter()
    model.denoise(ctx, proprio.to(model.dtype), domain, model.draw_noise(1), steps)
    t2 = time.perf_counter()
    return 1e3 * (t1 - t), 1e3 * (t2 - t1)


def _timed_lerobot(model, inputs, steps: int) -> tuple[float, float]:
    """(encode ms, denoise ms) of one dense call of LeRobot's: its own `generate_actions`, its `forward_vlm` timed
    through a wrapper (see `_timing_encode`)."""
    ids, images, mask, domain, proprio = inputs
    t = time.perf_counter()
    model.encode_ms = 0.0
    model.generate_actions(ids, images, mask, domain, proprio, steps=steps)
    total = 1e3 * (time.perf_counter() - t)
    return model.encode_ms, total - model.encode_ms


def _timing_encode(model) -> None:
    """Make LeRobot's XVLAModel add its `forward_vlm` time to `model.encode_ms`."""
    inner = model.forward_vlm
    model.encode_ms = 0.0

    def timed(*a, **k):
        t = time.perf_counter()
        out = inner(*a, **k)
        model.encode_ms += 1e3 * (time.perf_counter() - t)
        return out

    model.forward_vlm = timed


def _model(cfg, calls: int, compile: bool) -> dict:
    theirs, ours = _lerobot_pair(cfg)
    _timing_encode(theirs)
    inputs = bench_inputs(cfg)
    with torch.inference_mode():
        torch.manual_seed(3)
        a_theirs = theirs.generate_actions(*inputs, steps=cfg.num_steps)
        torch.manual_seed(3)
        a_ours = ours.generate_actions(*inputs)
    res: dict = {"calls": calls, "actions_max_abs_diff": (a_ours - a_theirs).abs().max().item()}
    times = {"ours": ([], []), "lerobot": ([], [])}
    with torch.inference_mode():
        for i in range(calls + 1):  # interleaved; the first round warms up
            for name, m, timed in (("lerobot", theirs, _timed_lerobot), ("ours", ours, _timed_ours)):
                e, d = timed(m, inputs, cfg.num_steps)
                if i:
                    times[name][0].append(e)
                    times[name][1].append(d)
    for name, (e, d) in times.items():
        res[f"{name}_prefill_ms"], res[f"{name}_denoise_ms"] = median(e), median(d)
        res[f"{name}_ms"] = median([a + b for a, b in zip(e, d)])
    res["speedup_vs_lerobot"] = res["lerobot_ms"] / res["ours_ms"]
    res["speedup_denoise"] = res["lerobot_denoise_ms"] / res["ours_denoise_ms"]
    with torch.inference_mode():
        ctx = ours.encode(*inputs[:3])
        res["ffn_share_denoise"] = ffn_share(ours, ctx, inputs[4].to(ours.dtype), inputs[3], ours.draw_noise(1))
    if compile:
        res.update(_compiled(theirs, ours, inputs, cfg, calls))
    return res


def _compiled(theirs, ours, inputs, cfg, calls: int) -> dict:
    """LeRobot's transformer under torch.compile (inductor), timed against our eager denoise."""
    eager = theirs.transformer
    try:
        theirs.transformer = torch.compile(eager)
        t = time.perf_counter()
        with torch.inference_mode():
            _timed_lerobot(theirs, inputs, cfg.num_steps)
        compile_s = time.perf_counter() - t
        comp, mine = [], []
        with torch.inference_mode():
            for _ in range(calls):
                comp.append(_timed_lerobot(theirs, inputs, cfg.num_steps)[1])
                mine.append(_timed_ours(ours, inputs, cfg.num_steps)[1])
    except Exception as exc:  # noqa: BLE001 — compile's failure modes are many; the reason is the result
        return {"compile_error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"}
    finally:
        theirs.transformer = eager
    return {"lerobot_compiled_denoise_ms": median(comp), "ours_denoise_ms_beside_compiled": median(mine),
            "speedup_denoise_vs_compiled": median(comp) / median(mine), "compile_s": compile_s}


def _cache(cfg, calls: int) -> dict:
    from runtime.xvla.caches import CachedXVLA, compact_from_call, reconstruct_xvla_entry

    model = XVLA.from_config(cfg, seed=0)
    ids, images, mask, domain, proprio = bench_inputs(cfg)
    proprio = proprio.to(model.dtype)
    with torch.inference_mode():
        ref = compact_from_call(model.encode(ids, images, mask), proprio, domain,
                                model.draw_noise(1, torch.Generator().manual_seed(1)))
        t = time.perf_counter()
        entry = reconstruct_xvla_entry(model, ref.half(), rho_n=max(r.rho_n for r in PRESETS.values()))
        reconstruct_ms = 1e3 * (time.perf_counter() - t)
        cur_images = moved(images, 1)
        t = time.perf_counter()
        ctx = model.encode(ids, cur_images, mask)
        encode_ms = 1e3 * (time.perf_counter() - t)
    noise = model.draw_noise(1, torch.Generator().manual_seed(2))
    f = ffn_share(model, ctx, proprio, domain, noise)
    cached = CachedXVLA(model)
    gather_ms = {name: cached.prepare(entry, r.rho_n) for name, r in PRESETS.items()}
    out: dict = {}
    for attempt in range(1, MAX_ATTEMPTS + 1):
        out = _measure_cache(cfg, model, cached, entry, (ids, cur_images, mask), ctx, proprio, domain, noise, calls, f)
        over = [f"{n} {ph} {p[ph + '_speedup']:.2f}x > bound {p[ph + '_bound']:.2f}x" for n in PRESETS
                for ph in ("denoise", "e2e") if (p := out[n])[ph + "_speedup"] > DISTURBED * p[ph + "_bound"]]
        out.update({"attempts": attempt, "disturbed": over})
        if not over:
            break
    for name in PRESETS:
        out[name]["gather_ms"] = gather_ms[name]
    out.update({"reconstruct_ms": reconstruct_ms, "first_encode_ms": encode_ms,
                "entry_compact_bytes": ref.half().nbytes(), "entry_reconstructed_bytes": entry.nbytes()})
    return out


def _measure_cache(cfg, model, cached, entry, enc_inputs, ctx, proprio, domain, noise, calls: int, f: float) -> dict:
    times = {m: {"prefill": [], "denoise": []} for m in ["dense", *PRESETS]}
    actions, stats = {}, {}
    with torch.inference_mode():
        for i in range(calls + 1):  # interleaved; the first round warms up
            t = time.perf_counter()
            model.encode(*enc_inputs)  # what every method pays before its loop
            enc = 1e3 * (time.perf_counter() - t)
            for method in times:
                a, st = cached.denoise(ctx, proprio, domain, noise, None if method == "dense" else entry,
                                       PRESETS.get(method, PRESETS["default"]))
                actions[method], stats[method] = a, st
                if i:
                    times[method]["prefill"].append(enc)
                    times[method]["denoise"].append(st.denoise_ms)
    med = {m: {k: median(v) for k, v in d.items()} for m, d in times.items()}
    dense = med["dense"]
    dense_total = dense["prefill"] + dense["denoise"]
    C, V, Ls, T = cfg.chunk_size, stats["dense"].context_rows, cfg.len_soft_prompts, cfg.num_steps
    anchors = len(groups_for(T))
    out: dict = {"calls": calls, "dense_prefill_ms": dense["prefill"], "dense_denoise_ms": dense["denoise"],
                 "dense_ms": dense_total, "ffn_share_denoise": f, "context_rows": V, "action_rows": C,
                 "soft_prompt_rows": Ls}
    ref = actions["dense"]
    for name, r in PRESETS.items():
        k, kn = top_count(r.rho_p, V), top_count(r.rho_n, cfg.mlp_dim)
        action_work = C * (anchors + (T - anchors) * kn / cfg.mlp_dim) / T
        r_d = (k + Ls + action_work) / (C + V + Ls)
        db = amdahl(f, r_d)
        m = med[name]
        e2e = m["prefill"] + m["denoise"]
        out[name] = {
            "rho_p": r.rho_p, "rho_n": r.rho_n, "denoise_ms": m["denoise"], "e2e_ms": e2e,
            "denoise_speedup": dense["denoise"] / m["denoise"], "denoise_bound": db,
            "denoise_frac_of_bound": dense["denoise"] / m["denoise"] / db,
            "e2e_speedup": dense_total / e2e, "e2e_bound": dense_total / (dense["prefill"] + dense["denoise"] / db),
            "work_fraction": r_d, "rows_fraction": k / V, "neuron_fraction": kn / cfg.mlp_dim,
            "action_rel_l2": ((actions[name] - ref).norm() / ref.norm()).item(),
        }
    return out


def table(r: dict) -> list[tuple[str, str, str]]:
    if r["kind"] == "model":
        rows = [("encode (Florence-2) ms", f"{r['ours_prefill_ms']:.1f}", f"{r['lerobot_prefill_ms']:.1f}"),
                ("denoise ms", f"{r['ours_denoise_ms']:.1f}", f"{r['lerobot_denoise_ms']:.1f}"),
                ("total ms", f"{r['ours_ms']:.1f}", f"{r['lerobot_ms']:.1f}"),
                ("speedup vs LeRobot", f"{r['speedup_vs_lerobot']:.2f}x", ""),
                ("block FFN share of denoise", f"{100 * r['ffn_share_denoise']:.1f} %", ""),
                ("max |Δaction| ours vs LeRobot", f"{r['actions_max_abs_diff']:.2e}", "")]
        if "compile_error" in r:
            rows.append(("torch.compile of LeRobot's transformer", "unavailable", r["compile_error"][:60]))
        elif "lerobot_compiled_denoise_ms" in r:
            rows.append(("denoise ms vs LeRobot compiled", f"{r['ours_denoise_ms_beside_compiled']:.1f}",
                         f"{r['lerobot_compiled_denoise_ms']:.1f}"))
        return rows
    rows = [("dense encode / denoise ms", f"{r['dense_prefill_ms']:.1f} / {r['dense_denoise_ms']:.1f}", ""),
            ("block FFN share of denoise", f"{100 * r['ffn_share_denoise']:.1f} %", "")]
    for name in PRESETS:
        p = r[name]
        rows += [(f"{name}: denoise speedup (bound)", f"{p['denoise_speedup']:.2f}x", f"{p['denoise_bound']:.2f}x"),
                 (f"{name}: end-to-end speedup (bound)", f"{p['e2e_speedup']:.2f}x", f"{p['e2e_bound']:.2f}x"),
                 (f"{name}: action rel. L2 vs dense", f"{p['action_rel_l2']:.3f}", "")]
    if r["disturbed"]:
        rows.append(("DISTURBED (speedup above its bound)", f"after {r['attempts']} runs", "; ".join(r["disturbed"])[:120]))
    return rows
