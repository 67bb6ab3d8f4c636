"""`rmuscle validate`: is this pack intact, made for this model, covering the task, and faithful?

* integrity — format, version, schema, and every array's checksum and chunk count;
* compatibility — the pack's model fingerprint against the given model;
* coverage — every region and cluster has at least `min_entries` entries, initial-state
  entries exist, and a leave-one-episode-out retrieval self-test: the share of calls whose
  best reference from another episode reaches the fallback cosine threshold;
* fidelity — held-out calls replayed cached (with a reference retrieved from other episodes,
  at the pack's ratios) against dense: action cosine, max error, gripper agreement, and how far
  the caches move a chunk compared with resampling the flow noise (the policy's own spread).
  Raw-action cosine alone is forgiving: joint angles are large, so a 0.1 rad error barely moves it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from runtime.pack import FingerprintMismatch, Pack, open_pack


@dataclass
class Thresholds:
    min_entries: int = 2  # per region and per cluster
    fallback_cosine: float | None = None  # None: the pack's calibrated threshold, as deploy uses it
    min_retrieval_share: float = 0.9
    min_action_cosine: float = 0.98
    min_gripper_agreement: float = 0.95
    fidelity_calls: int = 12
    top_t: int = 4
    max_error_vs_noise: float = 0.5  # median RMS(cached − dense) / RMS(dense with other noise − dense)


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    data: dict = field(default_factory=dict)


@dataclass
class ValidationReport:
    pack: str
    checks: list[Check]

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    def as_dict(self) -> dict:
        return {"pack": self.pack, "ok": self.ok, "checks": [asdict(c) for c in self.checks]}


def integrity(pack: Pack) -> Check:
    problems = pack.verify()
    return Check("integrity", not problems, "; ".join(problems) or f"{len(pack.attrs['manifest'])} arrays match their checksums")


def coverage(pack: Pack, th: Thresholds) -> list[Check]:
    from runtime.retrieval import best_other_episode_cosine, normalise_rows

    region = pack.array("entries/region")
    cluster = pack.array("entries/cluster")
    out = []
    for label, values in (("regions", region), ("clusters", cluster)):
        counts = {int(v): int((values == v).sum()) for v in np.unique(values) if v >= 0}
        thin = {k: v for k, v in counts.items() if v < th.min_entries}
        out.append(Check(f"coverage.{label}", not thin,
                         f"{label} below {th.min_entries} entries: {thin}" if thin else f"{len(counts)} {label}, each ≥ {th.min_entries} entries",
                         {"counts": counts}))
    initial = int(pack.array("entries/initial").sum())
    out.append(Check("coverage.initial", initial > 0, f"{initial} initial-state entries" if initial else
                     "no initial-state entries: the first call of an episode has no reference"))
    episode = pack.array("entries/episode")
    keys = normalise_rows(pack.array("entries/features").reshape(pack.num_entries, -1))
    best = np.maximum(best_other_episode_cosine(keys, episode, np.arange(len(keys))), -1.0)  # -1: no other episode
    threshold = pack.fallback_cosine if th.fallback_cosine is None else th.fallback_cosine
    share = float((best >= threshold).mean())
    single = len(np.unique(episode)) < 2
    out.append(Check("coverage.retrieval", not single and share >= th.min_retrieval_share,
                     "one episode only: nothing to retrieve from held out" if single else
                     f"{100 * share:.1f} % of held-out calls find a reference with cosine ≥ {threshold:.3f} "
                     f"(need {100 * th.min_retrieval_share:.0f} %)",
                     {"share": share, "threshold": threshold, "share_at_0.8": float((best >= 0.8).mean()),
                      "median_best_cosine": float(np.median(best))}))
    return out


def error_vs_noise(dense: np.ndarray, resampled: np.ndarray, cached: np.ndarray) -> float:
    """RMS(cached − dense) / RMS(resampled − dense), all in normalised action units: 1 means the
    caches move a chunk as far as drawing another flow noise does."""
    spread = float(np.sqrt(np.mean((resampled - dense) ** 2)))
    return float(np.sqrt(np.mean((cached - dense) ** 2))) / max(spread, 1e-9)


def fidelity(pack: Pack, bundle, th: Thresholds, ratios: tuple[float, float] | None = None) -> Check:
    """Held-out calls cached (at `ratios`, default the pack's) against dense; see the module doc."""
    import torch

    from runtime.caches import CachedPi05, Ratios
    from runtime.policy import finish_actions
    from runtime.retrieval import normalise_rows, retrieve

    model, cfg = bundle.model, bundle.cfg
    episode = pack.array("entries/episode")
    if len(np.unique(episode)) < 2:
        return Check("fidelity", False, "needs entries from at least two episodes")
    keys = normalise_rows(pack.array("entries/features").reshape(pack.num_entries, -1))
    hist = pack.array("entries/history")
    seeds = pack.array("entries/noise_seed")
    picks = np.unique(np.linspace(0, pack.num_entries - 1, min(th.fidelity_calls, pack.num_entries)).astype(int))
    cached = CachedPi05(model)
    rho_p, rho_n = ratios or pack.ratios
    cosines, errors, grip, vs_noise = [], [], [], []
    gripper_cols = [c for c in range(6, bundle.action_dim, 7)]
    for i in picks:
        match = retrieve(keys[i], hist[i], keys, hist, th.top_t, allowed=episode != episode[i])
        entry = pack.reconstruct(model, match.index)
        cur = pack.compact_inputs(int(i))
        feats = [f[None] for f in cur.features]
        args = (None, [m.view(1) for m in cur.img_masks], cur.tokens[None], cur.token_mask[None])
        gen = torch.Generator().manual_seed(int(seeds[i]))
        noise, other = (torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=gen) for _ in range(2))
        with torch.inference_mode():
            prefix = model.prefill(*args, features=feats)
            dense, resampled = model.denoise(prefix, noise), model.denoise(prefix, other)
        approx, _ = cached.run(args, entry, Ratios(rho_p, rho_n), noise, features=feats)
        d = bundle.action_dim
        vs_noise.append(error_vs_noise(dense[0, :, :d].numpy(), resampled[0, :, :d].numpy(), approx[0, :, :d].numpy()))
        a, b = finish_actions(bundle, dense)[0], finish_actions(bundle, approx)[0]
        cosines.append(float(np.dot(a.ravel(), b.ravel()) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)))
        errors.append(float(np.abs(a - b).max()))
        if gripper_cols:
            grip.append(float(np.mean((a[:, gripper_cols] > 0.5) == (b[:, gripper_cols] > 0.5))))
    c, g = float(np.min(cosines)), float(np.mean(grip)) if grip else 1.0
    r = float(np.median(vs_noise))
    ok = c >= th.min_action_cosine and g >= th.min_gripper_agreement and r <= th.max_error_vs_noise
    detail = (f"{len(picks)} held-out calls: min action cosine {c:.4f} (need {th.min_action_cosine}), "
              f"max error {max(errors):.4f}, gripper agreement {100 * g:.1f} % (need {100 * th.min_gripper_agreement:.0f} %), "
              f"caches move a chunk {r:.2f}x as far as resampling the noise (median; allowed {th.max_error_vs_noise})")
    if r > th.max_error_vs_noise:
        detail += f"; at ρp={rho_p}, ρn={rho_n} expect lost success: rebuild the pack at a slower preset"
    return Check("fidelity", ok, detail,
                 {"calls": len(picks), "min_cosine": c, "mean_cosine": float(np.mean(cosines)),
                  "max_error": float(max(errors)), "gripper_agreement": g, "error_vs_noise": r,
                  "error_vs_noise_per_call": [float(x) for x in vs_noise]})


def validate(url: str, model: str | None = "embedded", thresholds: Thresholds | None = None,
             storage_options: dict | None = None, pack: Pack | None = None) -> ValidationReport:
    """Raises PackError (exit 2) when the pack cannot be read at all."""
    th = thresholds or Thresholds()
    pack = pack or open_pack(url, storage_options)
    checks = [integrity(pack)]
    if not checks[0].ok:  # nothing else is trustworthy on damaged data
        return ValidationReport(str(url), checks)
    bundle = None
    if model is not None:
        from runtime.pack import check_fingerprint
        from runtime.policy import load_bundle

        bundle = load_bundle(model)
        try:
            check_fingerprint(pack, bundle.fingerprint())
            checks.append(Check("compatibility", True, f"built for this model ({pack.model_fingerprint})"))
        except FingerprintMismatch as exc:
            checks.append(Check("compatibility", False, str(exc)))
            bundle = None
    checks += coverage(pack, th)
    if bundle is not None:
        checks.append(fidelity(pack, bundle, th))
    return ValidationReport(str(url), checks)
