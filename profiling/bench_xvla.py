"""X-VLA benchmarks: `python -m profiling.bench model|cache|breakdown --config xvla_bench`.

* model: our dense X-VLA against LeRobot's XVLAPolicy (the same weights, loaded into ours),
  interleaved; and against `torch.compile` of LeRobot's per-step transformer (the paper's
  X-VLA baseline), where compile works on this machine.
* cache: dense vs Fast/Default/Slow with both caches in the denoising loop. The denoise bound
  is Amdahl's `1/((1−f)+f·r)` with f the measured share of the dense loop spent in the blocks
  and r the fraction of block work still done: every per-row operation (norms, projections,
  FFN) and the attention's queries scale with the rows run, [C action | ⌈ρp·V⌉ context | Ls
  prompts] of N; the FFN share of it further with the action rows at ρn between anchors.
  End to end adds Florence-2, which the caches leave alone. Weights are random (seeded):
  action errors describe this model, not a policy.
* breakdown: where a dense call's time goes (Florence-2's vision tower and encoder, the encoder's
  FFN; per loop: norms, Q/K/V and output projections, attention core, FFN, the step-invariant
  part, the rest), the step-invariant reuse measured against recomputing it every step, and the
  Amdahl bound of each reuse from those shares.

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

# The presets, and Default combined with step skipping: 4 of the 10 steps (as many as DP-Cache skips), chosen by
# the reference (runtime/xvla/caches.py) → (ratios, steps skipped).
CACHED = {**{name: (r, 0) for name, r in PRESETS.items()}, "default_skip": (PRESETS["default"], 4)}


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


def loop_shares(model: XVLA, ctx, proprio, domain, noise) -> dict[str, float]:
    """Measured shares of the dense denoising loop spent in the blocks and, within them, in the block FFNs."""
    timer = ModuleTimer()
    blocks = model.transformer.blocks
    with torch.inference_mode(), timer.track({"blocks": list(blocks), "ffn": [b.mlp for b in blocks]}):
        t = time.perf_counter()
        model.denoise(ctx, proprio, domain, noise)
        total = 1e3 * (time.perf_counter() - t)
    return {k: v / total for k, v in timer.totals.items()}


def ffn_share(model: XVLA, ctx, proprio, domain, noise) -> float:
    """Measured share of the dense denoising loop spent in the block FFNs."""
    return loop_shares(model, ctx, proprio, domain, noise)["ffn"]


def block_work(cfg, V: int, k: int, kn: int, ffn_in_blocks: float, use_action: bool = True, skipped: int = 0) -> float:
    """Fraction of the dense blocks' work a cached loop still does per step it computes: rows [C | k of the V + Ls
    ranked] of N through everything per row and the attention's queries; in the FFN (`ffn_in_blocks` of the
    blocks' time) the action rows only at ρn between the anchors when `use_action` (`skipped` steps, never
    anchors, run nothing)."""
    C, Ls = cfg.chunk_size, cfg.len_soft_prompts
    T = cfg.num_steps - skipped
    N = C + V + Ls
    anchors = len(groups_for(cfg.num_steps))
    action = C * (anchors + (T - anchors) * kn / cfg.mlp_dim) / T if use_action else C
    return (1 - ffn_in_blocks) * (C + k) / N + ffn_in_blocks * (action + k) / N


def run(quick: bool = False, config: str = "xvla_bench", dtype: str = "float32", kind: str = "model",
        compile: bool = True) -> dict:
    """`kind` "model" or "cache"; `compile` False skips the torch.compile baseline (its build takes
    tens of seconds)."""
    cfg = xvla_config(config).replace(dtype=dtype)
    calls = 3 if quick else 7
    if kind not in ("model", "cache", "breakdown"):
        raise ValueError(f"kind {kind!r}: model, cache or breakdown")
    out = {"model": lambda: _model(cfg, calls, compile), "cache": lambda: _cache(cfg, calls),
           "breakdown": lambda: _breakdown(cfg, calls)}[kind]()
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
    f = loop_shares(model, ctx, proprio, domain, noise)
    cached = CachedXVLA(model)
    gather_ms = {name: cached.prepare(entry, r.rho_n) for name, (r, _) in CACHED.items()}
    out: dict = {}
    for attempt in range(1, MAX_ATTEMPTS + 1):
        out = _measure_cache(cfg, model, cached, entry, (ids, cur_images, mask), ctx, proprio, domain, noise, calls, f)
        over = [f"{n} {ph} {p[ph + '_speedup']:.2f}x > bound {p[ph + '_bound']:.2f}x"
                for ph in ("denoise", "e2e") for n in CACHED if (p := out[n])[ph + "_speedup"] > DISTURBED * p[ph + "_bound"]]
        out.update({"attempts": attempt, "disturbed": over})
        if not over:
            break
    for name in CACHED:
        out[name]["gather_ms"] = gather_ms[name]
    out.update({"reconstruct_ms": reconstruct_ms, "first_encode_ms": encode_ms,
                "entry_compact_bytes": ref.half().nbytes(), "entry_reconstructed_bytes": entry.nbytes()})
    return out


def _measure_cache(cfg, model, cached, entry, enc_inputs, ctx, proprio, domain, noise, calls: int, f: dict) -> dict:
    times = {m: {"prefill": [], "denoise": []} for m in ["dense", *CACHED]}
    actions, stats = {}, {}
    with torch.inference_mode():
        for i in range(calls + 1):  # interleaved; the first round warms up
            t = time.perf_counter()
            model.encode(*enc_inputs)  # what every method pays before its loop
            enc = 1e3 * (time.perf_counter() - t)
            for method in times:
                ratios, skip = CACHED.get(method, (PRESETS["default"], 0))
                a, st = cached.denoise(ctx, proprio, domain, noise, None if method == "dense" else entry, ratios,
                                       skip_steps=skip)
                actions[method], stats[method] = a, st
                if i:
                    times[method]["prefill"].append(enc)
                    times[method]["denoise"].append(st.denoise_ms)
    med = {m: {k: median(v) for k, v in d.items()} for m, d in times.items()}
    dense = med["dense"]
    dense_total = dense["prefill"] + dense["denoise"]
    C, Ls = cfg.chunk_size, cfg.len_soft_prompts
    V = stats["dense"].context_rows - Ls  # the Context Cache ranks the context rows and the soft prompts
    out: dict = {"calls": calls, "dense_prefill_ms": dense["prefill"], "dense_denoise_ms": dense["denoise"],
                 "dense_ms": dense_total, "block_share_denoise": f["blocks"], "ffn_share_denoise": f["ffn"],
                 "context_rows": V, "action_rows": C, "soft_prompt_rows": Ls}
    ref = actions["dense"]
    for name, (r, skip) in CACHED.items():
        k, kn = top_count(r.rho_p, V + Ls), top_count(r.rho_n, cfg.mlp_dim)
        r_d = block_work(cfg, V, k, kn, f["ffn"] / f["blocks"], skipped=skip)
        # a skipped step runs nothing of the loop: the bound scales the per-step time by the steps computed
        db = amdahl(f["blocks"], r_d) * cfg.num_steps / (cfg.num_steps - skip)
        m = med[name]
        e2e = m["prefill"] + m["denoise"]
        out[name] = {
            "rho_p": r.rho_p, "rho_n": r.rho_n, "steps_skipped": stats[name].steps_skipped, "denoise_ms": m["denoise"], "e2e_ms": e2e,
            "denoise_speedup": dense["denoise"] / m["denoise"], "denoise_bound": db,
            "denoise_frac_of_bound": dense["denoise"] / m["denoise"] / db,
            "e2e_speedup": dense_total / e2e, "e2e_bound": dense_total / (dense["prefill"] + dense["denoise"] / db),
            "work_fraction": r_d, "rows_fraction": k / (V + Ls), "neuron_fraction": kn / cfg.mlp_dim,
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
    if r["kind"] == "breakdown":
        return _breakdown_table(r)
    rows = [("dense encode / denoise ms", f"{r['dense_prefill_ms']:.1f} / {r['dense_denoise_ms']:.1f}", ""),
            ("blocks / block FFN share of denoise",
             f"{100 * r['block_share_denoise']:.1f} % / {100 * r['ffn_share_denoise']:.1f} %", "")]
    for name in (n for n in CACHED if n in r):
        p = r[name]
        rows += [(f"{name}: denoise speedup (bound)", f"{p['denoise_speedup']:.2f}x", f"{p['denoise_bound']:.2f}x"),
                 (f"{name}: end-to-end speedup (bound)", f"{p['e2e_speedup']:.2f}x", f"{p['e2e_bound']:.2f}x"),
                 (f"{name}: action rel. L2 vs dense", f"{p['action_rel_l2']:.3f}", "")]
    if r["disturbed"]:
        rows.append(("DISTURBED (speedup above its bound)", f"after {r['attempts']} runs", "; ".join(r["disturbed"])[:120]))
    return rows


class _MethodTimer:
    """Adds the wall time of instance methods to a ModuleTimer's totals. Tracked modules that run inside a method
    either keep their own rows (`exclude`: their time is taken out of the method's) or hand it to the method's row
    (`absorb`: taken out of theirs)."""

    def __init__(self, timer: ModuleTimer):
        self.timer = timer
        self.saved: list = []

    def wrap(self, obj, name: str, label: str, exclude: tuple[str, ...] = (), absorb: tuple[str, ...] = ()) -> None:
        inner, totals = getattr(obj, name), self.timer.totals
        totals.setdefault(label, 0.0)

        def timed(*a, **k):
            before = {lab: totals.get(lab, 0.0) for lab in (*exclude, *absorb)}
            t = time.perf_counter()
            out = inner(*a, **k)
            dt = 1e3 * (time.perf_counter() - t)
            for lab in absorb:
                totals[lab] = before[lab]
            totals[label] += dt - sum(totals.get(lab, 0.0) - before[lab] for lab in exclude)
            return out

        setattr(obj, name, timed)
        self.saved.append((obj, name))

    def restore(self) -> None:
        for obj, name in self.saved:
            delattr(obj, name)  # back to the class's method
        self.saved.clear()


ENCODE_PARTS = ("vision", "encoder", "encoder_ffn")
LOOP_PARTS = ("norms", "qkv", "attention_core", "proj", "ffn", "step_invariant")


def _breakdown(cfg, calls: int) -> dict:
    """The median of `calls` rounds (by end-to-end time): each part's ms (its share of an instrumented call times
    the plain call's time), the plain loop against one recomputing the step-invariant part every step, then the
    Amdahl bound of each reuse."""
    model = XVLA.from_config(cfg, seed=0)
    ids, images, mask, domain, proprio = bench_inputs(cfg)
    proprio = proprio.to(model.dtype)
    tr, vlm = model.transformer, model.vlm
    encoder = vlm.language_model.model.encoder
    enc_ffn = list({id(m): m for layer in encoder.layers for m in (layer.fc1, layer.activation_fn, layer.fc2)}.values())
    blocks = list(tr.blocks)
    noise = model.draw_noise(1, torch.Generator().manual_seed(2))
    parts: dict[str, list[float]] = {}
    with torch.inference_mode():
        ctx = model.encode(ids, images, mask)
        rows = tr.project_context(ctx, domain)
        per_step = lambda inv, x_t, p, t, d: tr(rows, x_t, p, t, d)  # noqa: E731 — the invariant part every step
        for i in range(calls + 1):  # the first round warms up
            timer = ModuleTimer()  # one instrumented call gives the parts; the hooks' cost stays out of the totals
            methods = _MethodTimer(timer)
            mods = {"encoder": [encoder], "encoder_ffn": enc_ffn,
                    "blocks": blocks, "norms": [n for b in blocks for n in (b.norm1, b.norm2)],
                    "qkv": [b.attn.qkv for b in blocks], "proj": [b.attn.proj for b in blocks],
                    "ffn": [b.mlp for b in blocks]}
            with timer.track(mods):
                for b in blocks:
                    methods.wrap(b.attn, "attend", "attention_core", exclude=("proj",))
                methods.wrap(tr, "step_invariant", "step_invariant", absorb=("norms", "qkv"))
                methods.wrap(vlm.vision_tower, "forward_features_unpool", "vision")  # DaViT, bypassing its forward()
                try:
                    t = time.perf_counter()
                    model.encode(ids, images, mask)
                    t1 = time.perf_counter()
                    model.denoise(ctx, proprio, domain, noise)
                    t2 = time.perf_counter()
                finally:
                    methods.restore()
            share = {k: v / (1e3 * (t1 - t) if k in ENCODE_PARTS else 1e3 * (t2 - t1)) for k, v in timer.totals.items()}
            t = time.perf_counter()
            model.encode(ids, images, mask)
            t1 = time.perf_counter()
            model.denoise(ctx, proprio, domain, noise)
            t2 = time.perf_counter()
            model.denoise(ctx, proprio, domain, noise, transformer_step=per_step)
            t3 = time.perf_counter()
            if i:
                enc, den = 1e3 * (t1 - t), 1e3 * (t2 - t1)
                got = {k: v * (enc if k in ENCODE_PARTS else den) for k, v in share.items()}
                got.update(encode=enc, denoise=den, unhoisted=1e3 * (t3 - t2),
                           encode_other=enc - got["vision"] - got["encoder"],
                           denoise_other=den - sum(got[k] for k in LOOP_PARTS))
                for key, v in got.items():
                    parts.setdefault(key, []).append(v)
    rounds = parts["encode"]
    mid = sorted(range(len(rounds)), key=lambda i: parts["encode"][i] + parts["denoise"][i])[len(rounds) // 2]
    m = {k: v[mid] for k, v in parts.items()}  # the median round's parts, so that they add up
    enc, den = m["encode"], m["denoise"]
    out: dict = {"calls": calls, "encode_ms": enc, "denoise_ms": den, "e2e_ms": enc + den,
                 "encode": {"vision_ms": m["vision"], "encoder_ms": m["encoder"], "encoder_ffn_ms": m["encoder_ffn"],
                            "other_ms": m["encode_other"]},
                 "denoise": {f"{k}_ms": m[k] for k in LOOP_PARTS} | {"other_ms": m["denoise_other"], "blocks_ms": m["blocks"]},
                 "denoise_unhoisted_ms": m["unhoisted"], "hoist_speedup": m["unhoisted"] / den,
                 "hoist_bound": (den + (cfg.num_steps - 1) * m["step_invariant"]) / den}
    C, Ls, L = cfg.chunk_size, cfg.len_soft_prompts, cfg.tokenizer_max_length
    V = ctx.vlm_features.shape[1] + ctx.aux_visual_inputs.shape[1]
    f_b, in_b = m["blocks"] / den, m["ffn"] / m["blocks"]
    img = ctx.vlm_features.shape[1] - L  # the main view's image rows in Florence-2's encoder (then the prompt)
    f_e = m["encoder_ffn"] / enc
    out.update({"context_rows": V, "action_rows": C, "soft_prompt_rows": Ls, "encoder_rows": img + L,
                "block_share_denoise": f_b, "ffn_share_denoise": m["ffn"] / den, "encoder_ffn_share_encode": f_e})
    bounds = {}
    for name, r in PRESETS.items():
        k, kn = top_count(r.rho_p, V + Ls), top_count(r.rho_n, cfg.mlp_dim)  # the ranked rows: context, prompts
        tokens = amdahl(f_b, block_work(cfg, V, k, kn, in_b, use_action=False))
        action = amdahl(f_b, block_work(cfg, V, V + Ls, kn, in_b))
        both = amdahl(f_b, block_work(cfg, V, k, kn, in_b))
        enc_cache = amdahl(f_e, (top_count(r.rho_p, img) + L) / (img + L))  # the encoder FFN's rows at ρp
        bounds[name] = {"rho_p": r.rho_p, "rho_n": r.rho_n, "denoise_token_sparsity": tokens,
                        "denoise_action_cache": action, "denoise_both": both,
                        "e2e_both": (enc + den) / (enc + den / both), "encode_context_cache": enc_cache,
                        "e2e_both_and_encode_cache": (enc + den) / (enc / enc_cache + den / both)}
    out["bounds"] = bounds
    return out


def _breakdown_table(r: dict) -> list[tuple[str, str, str]]:
    rows = [("encode ms (vision tower / encoder / its FFN)", f"{r['encode_ms']:.1f}",
             f"{r['encode']['vision_ms']:.1f} / {r['encode']['encoder_ms']:.1f} / {r['encode']['encoder_ffn_ms']:.1f}"),
            ("denoise ms (step-invariant part recomputed each step)", f"{r['denoise_ms']:.1f}",
             f"{r['denoise_unhoisted_ms']:.1f}")]
    rows += [(f"  {k.removesuffix('_ms')} ms", f"{v:.1f}", f"{100 * v / r['denoise_ms']:.1f} %")
             for k, v in r["denoise"].items()]
    rows.append(("step-invariant reuse speedup (bound)", f"{r['hoist_speedup']:.3f}x", f"{r['hoist_bound']:.3f}x"))
    for name, b in r["bounds"].items():
        rows.append((f"{name}: bounds tokens / action / both (e2e)",
                     f"{b['denoise_token_sparsity']:.2f}x / {b['denoise_action_cache']:.2f}x / {b['denoise_both']:.2f}x",
                     f"{b['e2e_both']:.2f}x; +encode cache {b['e2e_both_and_encode_cache']:.2f}x"))
    return rows
