"""`rmuscle validate`: is this pack intact, made for this model, covering the task, and faithful?

* integrity — format, version, schema, and every array's checksum and chunk count;
* compatibility — the pack's model fingerprint against the given model;
* coverage — every region and cluster has at least `min_entries` entries, initial-state
  entries exist, and a leave-one-episode-out retrieval self-test: the share of calls whose
  best reference from another episode reaches the fallback cosine threshold;
* fidelity — what can be decided from a pack, and what can only be measured (the rule and its
  evidence: docs/pack_format.md, BENCHMARKS.md "validate"):
  - decides: *consistency*, whether the served references are what this model builds from the
    stored inputs (masks rebuilt from an entry's compact inputs and its recorded flow-noise seed,
    prompt tokens re-made from its state and instruction, joint histories from the states); and
    *coverage at the pack's ratios*, on held-out calls each cached against a reference retrieved
    from another episode: the share of the visual FFN-output change the recomputed rows hold, and
    the share of the expert contribution the reference's masks hold at its non-anchor steps;
  - measures and warns: how far the caches move a chunk against resampling the flow noise (the
    policy's own spread), raw-action cosine and gripper agreement. How much of that a policy
    tolerates closed loop is a property of the policy, not of the pack: the same figure lost 17
    points on one embedded policy and nothing on another. `strict` makes them fail.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from runtime.arrays import to_numpy
from runtime.pack import MIN_MASK_OVERLAP, FingerprintMismatch, Pack, open_pack
from runtime import pack_schema as col


@dataclass
class Thresholds:
    min_entries: int = 2  # per region and per cluster
    fallback_cosine: float | None = None  # None: the pack's calibrated threshold, as deploy uses it
    min_retrieval_share: float = 0.9
    min_action_cosine: float = 0.98  # measured: warns (fails when strict)
    min_gripper_agreement: float = 0.95  # measured: warns (fails when strict)
    fidelity_calls: int = 12
    top_t: int = 4
    max_error_vs_noise: float = 0.5  # measured: median RMS(cached − dense) / RMS(dense, other noise − dense)
    min_consistency: float = MIN_MASK_OVERLAP  # decides: mean overlap of stored and rebuilt masks
    min_token_coverage: float = 0.3  # decides: share of the visual FFN-output change recomputed
    min_neuron_coverage: float = 0.5  # decides: share of the expert contribution the masks hold
    strict: bool = False  # the measured figures fail instead of warning


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    data: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    remedy: str = ""  # what to do when it fails: the commands to run, or the threshold to lower


@dataclass
class ValidationReport:
    pack: str
    checks: list[Check]

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    @property
    def warnings(self) -> list[str]:
        return [f"{c.name}: {w}" for c in self.checks for w in c.warnings]

    def as_dict(self) -> dict:
        return {"pack": self.pack, "ok": self.ok, "warnings": self.warnings, "checks": [asdict(c) for c in self.checks]}


def integrity(pack: Pack) -> Check:
    """Every checksum and chunk count against the manifest, then the value ranges serve relies on."""
    problems = pack.verify()
    problems = problems or pack.check_values()
    return Check("integrity", not problems, "; ".join(problems)
                 or f"{len(pack.attrs['manifest'])} arrays match their checksums; values in range",
                 remedy=f"the pack is damaged: {_rebuild(pack)}" if problems else "")


def coverage(pack: Pack, th: Thresholds) -> list[Check]:
    from runtime.retrieval import best_other_episode_cosine, normalise_rows

    region = pack.array(col.REGION)
    cluster = pack.array(col.CLUSTER)
    out = []
    episode = pack.array(col.EPISODE)
    for label, values in (("regions", region), ("clusters", cluster)):
        counts = {int(v): int((values == v).sum()) for v in np.unique(values) if v >= 0}
        thin = {k: v for k, v in counts.items() if v < th.min_entries}
        episodes = {k: len(np.unique(episode[values == k])) for k in thin}
        out.append(Check(f"coverage.{label}", not thin,
                         f"{label} below {th.min_entries} entries: " + ", ".join(
                             f"{label[:-1]} {k} has {v} (from {episodes[k]} episode{'s' * (episodes[k] != 1)})"
                             for k, v in thin.items()) if thin else f"{len(counts)} {label}, each ≥ {th.min_entries} entries",
                         {"counts": counts, "thin": thin, "thin_episodes": episodes},
                         remedy=_thin_remedy(pack, label, thin, region, cluster, th) if thin else ""))
    initial = int(pack.array(col.INITIAL).sum())
    out.append(Check("coverage.initial", initial > 0, f"{initial} initial-state entries" if initial else
                     "no initial-state entries: the first call of an episode has no reference",
                     remedy="" if initial else f"rebuild from episodes recorded from their first call: "
                                               f"{_rebuild(pack)}"))
    keys = normalise_rows(pack.array(col.FEATURES).reshape(pack.num_entries, -1))
    best = np.maximum(best_other_episode_cosine(keys, episode, np.arange(len(keys))), -1.0)  # -1: no other episode
    threshold = pack.fallback_cosine if th.fallback_cosine is None else th.fallback_cosine
    share = float((best >= threshold).mean())
    single = len(np.unique(episode)) < 2
    out.append(Check("coverage.retrieval", not single and share >= th.min_retrieval_share,
                     "one episode only: nothing to retrieve from held out" if single else
                     f"{100 * share:.1f} % of held-out calls find a reference with cosine ≥ {threshold:.3f} "
                     f"(need {100 * th.min_retrieval_share:.0f} %)",
                     {"share": share, "threshold": threshold, "share_at_0.8": float((best >= 0.8).mean()),
                      "median_best_cosine": float(np.median(best))},
                     remedy=f"record more episodes of the task (references to retrieve), then {_rebuild(pack)}; or "
                            f"lower --min-retrieval-share (now {th.min_retrieval_share})"))
    return out


def _source_dataset(pack: Pack) -> str:
    return pack.attrs.get("source_dataset") or "DATASET"


def _rebuild(pack: Pack, model: str | None = None) -> str:
    """The command that rebuilds `pack` from its dataset (with `model`, when another is to build it)."""
    with_model = f" --model {model}" if model is not None else ""
    return f"`rmuscle build-pack {_source_dataset(pack)}{with_model} --out {pack.url} --overwrite`"


def _thin_remedy(pack: Pack, label: str, thin: dict, region: np.ndarray, cluster: np.ndarray, th: Thresholds) -> str:
    """Where to record more for the thin regions or clusters, the command, and the threshold to lower instead."""
    ds = _source_dataset(pack)
    values = region if label == "regions" else cluster
    regions = sorted({int(r) for k in thin for r in np.unique(region[values == k]) if r >= 0})
    where = f" in region(s) {regions}" if regions else ""
    fill = (f"`rmuscle cluster {ds} --fill` records them on the workstation" if label == "clusters" else
            f"`rmuscle record --task {pack.task} --out {ds} --resume --episodes-per-region N` on the workstation")
    return (f"record more episodes{where} ({fill}; on your robot, more `rmuscle serve --record` episodes there), then "
            f"{_rebuild(pack)}; or lower --min-entries (now {th.min_entries})")


def error_vs_noise(dense: np.ndarray, resampled: np.ndarray, cached: np.ndarray) -> float:
    """RMS(cached − dense) / RMS(resampled − dense), all in normalised action units: 1 means the
    caches move a chunk as far as drawing another flow noise does."""
    spread = float(np.sqrt(np.mean((resampled - dense) ** 2)))
    return float(np.sqrt(np.mean((cached - dense) ** 2))) / max(spread, 1e-9)


def consistency(pack: Pack, bundle, entries, min_consistency: float = MIN_MASK_OVERLAP) -> tuple[dict, list[str], str]:
    """Are these entries (the references the fidelity check used) what this model builds from their stored inputs?
    The family's runner checks what its entries hold (π0.5: masks rebuilt from the compact inputs and the recorded
    noise seed, prompt tokens re-made from the stored state; X-VLA: proprio and domain re-made); every family's
    joint histories must end in their entry's state and continue the episode's previous one → (figures, failures,
    what agreed)."""
    from runtime.family import runner_for

    cons, failed, agreed = runner_for(bundle).consistency(pack, entries, min_consistency)
    cons["histories_match"] = _histories_match(pack)
    if cons["histories_match"] < 1.0:
        failed.append(_HISTORY_FAIL.format(100 * (1 - cons["histories_match"])))
    return cons, failed, f"{agreed} and histories 100 %"


def _histories_match(pack: Pack) -> float:
    """The share of joint histories that end in their entry's state and continue its episode's previous one."""
    state = pack.array(col.STATE)
    history, episode, step = pack.array(col.HISTORY), pack.array(col.EPISODE), pack.array(col.STEP)
    at = {(int(e), int(t)): i for i, (e, t) in enumerate(zip(episode, step))}
    history_ok = []
    for i in range(pack.num_entries):
        prev = at.get((int(episode[i]), int(step[i]) - 1))
        ok = np.array_equal(history[i, -1], state[i])
        if prev is not None and history.shape[1] > 1:
            ok = ok and np.array_equal(history[i, -2], state[prev])
        history_ok.append(bool(ok))
    return float(np.mean(history_ok))


def fidelity(pack: Pack, bundle, th: Thresholds, ratios: tuple[float, float] | None = None) -> Check:
    """Held-out calls cached (at `ratios`, default the pack's) against dense; see the module doc."""
    episode = pack.array(col.EPISODE)
    if len(np.unique(episode)) < 2:
        return Check("fidelity", False, "needs entries from at least two episodes",
                     remedy=f"record at least one more successful episode, then {_rebuild(pack)}")
    rho_p, rho_n = ratios or pack.ratios
    m, cons, failed, agreed = _measure(pack, bundle, th, rho_p, rho_n)
    check = _judge(m, cons, failed, agreed, th, rho_p, rho_n)
    if not check.ok:
        check.remedy = (f"if this model built the pack, its stored inputs no longer rebuild what it holds: {_rebuild(pack)}; "
                        "if coverage is short, choose higher ratios (`rmuscle profile DATASET`, then `rmuscle build-pack "
                        "--profile`) or lower --min-token-coverage/--min-neuron-coverage")
    return check


def _measure(pack: Pack, bundle, th: Thresholds, rho_p: float, rho_n: float):
    """Per held-out entry, a reference from another episode (as deploy retrieves it) rebuilt into an entry; per
    cached layer the share of the context rows' FFN-output change its drift ranking recomputes and the share of
    the action FFNs' contribution its masks hold; then the cached call against dense and resampled."""
    from profiling.coverage import mask_coverage, token_coverage
    from runtime.caches import drift
    from runtime.family import runner_for
    from runtime.ratios import Ratios, top_count
    from runtime.retrieval import normalise_rows, retrieve

    runner = runner_for(bundle)
    episode, hist, states = pack.array(col.EPISODE), pack.array(col.HISTORY), pack.array(col.STATE)
    keys = normalise_rows(pack.array(col.FEATURES).reshape(pack.num_entries, -1))
    picks = np.unique(np.linspace(0, pack.num_entries - 1, min(th.fidelity_calls, pack.num_entries)).astype(int))
    groups, layout = pack.attrs["groups"], pack.arm_layout
    gripper_cols = layout.grippers if bundle.action_dim == int(pack.attrs["sizes"]["state_dim"]) else []
    m = Measured()
    for i in picks:
        match = retrieve(keys[i], hist[i], keys, hist, th.top_t, allowed=episode != episode[i], layout=layout)
        m.refs.append(match.index)
        call = runner.fidelity_call(pack, int(i), pack.reconstruct(bundle.model, match.index), Ratios(rho_p, rho_n))
        k_n = top_count(rho_n, call.contributions.shape[-1])
        m.tokens_cov.append(float(np.mean([
            token_coverage(to_numpy(drift(x, xr)), to_numpy((y - yr).float().square().sum(-1)), [rho_p])["input_ranked"][0]
            for x, y, xr, yr in zip(call.x, call.y, call.x_ref, call.y_ref)])))
        m.neurons_cov.append(mask_coverage(to_numpy(call.contributions), [[to_numpy(g) for g in ms] for ms in call.masks],
                                           groups, k_n))
        m.compare(bundle, call.dense, call.resampled, call.approx, gripper_cols, states[i])
    cons, failed, agreed = consistency(pack, bundle, sorted(set(m.refs)), th.min_consistency)
    return m, cons, failed, agreed


_HISTORY_FAIL = ("{:.0f} % of the joint histories do not follow their entries' states: the entries are mixed up; "
                 "rebuild the pack")


@dataclass
class Measured:
    """Per held-out call: what the caches recompute of the change, and how far they move the chunk."""

    tokens_cov: list = field(default_factory=list)
    neurons_cov: list = field(default_factory=list)
    cosines: list = field(default_factory=list)
    errors: list = field(default_factory=list)
    grip: list = field(default_factory=list)
    vs_noise: list = field(default_factory=list)
    refs: list = field(default_factory=list)

    def compare(self, bundle, dense, resampled, approx, gripper_cols, state) -> None:
        """Model-space chunks [1, C, ≥A] of the call whose raw state is `state`: error against resampling, then
        robot-target cosine, error, grippers (relative joints made absolute with that state on both sides)."""
        from runtime.policy import finish_actions

        d = bundle.action_dim
        self.vs_noise.append(error_vs_noise(*(to_numpy(t[0, :, :d]) for t in (dense, resampled, approx))))
        a, b = finish_actions(bundle, dense, [state])[0], finish_actions(bundle, approx, [state])[0]
        self.cosines.append(float(np.dot(a.ravel(), b.ravel()) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)))
        self.errors.append(float(np.abs(a - b).max()))
        if gripper_cols:
            self.grip.append(float(np.mean((a[:, gripper_cols] > 0.5) == (b[:, gripper_cols] > 0.5))))


def _judge(m: Measured, cons: dict, failed: list[str], agreed: str, th: Thresholds, rho_p: float, rho_n: float) -> Check:
    """`agreed`: what the family's consistency check found in agreement, for a pack that passes."""
    cosines, errors, grip, vs_noise = m.cosines, m.errors, m.grip, m.vs_noise
    tokens_cov, neurons_cov = m.tokens_cov, m.neurons_cov
    c, g, r = float(np.min(cosines)), float(np.mean(grip)) if grip else 1.0, float(np.median(vs_noise))
    tok, neu = float(np.mean(tokens_cov)), float(np.mean(neurons_cov))
    n = len(tokens_cov)
    if tok < th.min_token_coverage or neu < th.min_neuron_coverage:
        failed.append(f"at ρp={rho_p}, ρn={rho_n} the caches recompute too little: the recomputed rows hold {100 * tok:.0f} % "
                      f"of the visual FFN-output change (need {100 * th.min_token_coverage:.0f} %), the masks "
                      f"{100 * neu:.0f} % of the expert contribution (need {100 * th.min_neuron_coverage:.0f} %); "
                      "rebuild at a preset or the ratios `rmuscle profile` chooses")
    measured = (f"caches move a chunk {r:.2f}x as far as resampling the flow noise (median), min action cosine {c:.4f}, "
                f"max error {max(errors):.4f}, gripper agreement {100 * g:.1f} %")
    warnings = []
    if r > th.max_error_vs_noise:
        warnings.append(f"the caches move a chunk {r:.2f}x as far as resampling the flow noise does (above "
                        f"{th.max_error_vs_noise}); whether this policy tolerates that only closed-loop runs tell "
                        "(`rmuscle profile --sweep`; BENCHMARKS.md, validate)")
    if c < th.min_action_cosine:
        warnings.append(f"min action cosine {c:.4f} is below {th.min_action_cosine}")
    if g < th.min_gripper_agreement:
        warnings.append(f"gripper agreement {100 * g:.1f} % is below {100 * th.min_gripper_agreement:.0f} %")
    if th.strict and warnings:
        failed += [f"(strict) {w}" for w in warnings]
        warnings = []
    if failed:
        detail = "; ".join(failed) + f" [{n} held-out calls; {measured}]"
    else:
        detail = (f"{n} held-out calls: consistent with this model ({agreed}); at ρp={rho_p}, ρn={rho_n} the recomputed rows hold "
                  f"{100 * tok:.0f} % of the visual FFN-output change, the masks {100 * neu:.0f} % of the expert "
                  f"contribution; measured: {measured}")
    return Check("fidelity", not failed, detail, data=
                 {"calls": n, "rho_p": rho_p, "rho_n": rho_n, "consistency": cons,
                  "token_coverage": tok, "neuron_coverage": neu,
                  "token_coverage_per_call": tokens_cov, "neuron_coverage_per_call": neurons_cov,
                  "min_cosine": c, "mean_cosine": float(np.mean(cosines)), "max_error": float(max(errors)),
                  "gripper_agreement": g, "error_vs_noise": r, "error_vs_noise_per_call": [float(x) for x in vs_noise]},
        warnings=warnings)


def validate(url: str, model: str | None = "embedded", thresholds: Thresholds | None = None,
             storage_options: dict | None = None, pack: Pack | None = None, dtype: str | None = None) -> ValidationReport:
    """Raises PackError (exit 2) when the pack cannot be read at all. `dtype`: the precision to check
    the pack's fidelity in (the one it will be served in; None: the model's as given)."""
    th = thresholds or Thresholds()
    pack = pack or open_pack(url, storage_options)
    checks = [integrity(pack)]
    if not checks[0].ok:  # nothing else is trustworthy on damaged data
        return ValidationReport(str(url), checks)
    bundle = None
    if model is not None:
        from runtime.pack import check_fingerprint
        from runtime.policy import load_bundle

        bundle = load_bundle(model, dtype=dtype)
        try:
            check_fingerprint(pack, bundle.fingerprint(), bundle.family, bundle.cfg)
            checks.append(Check("compatibility", True, f"built for this model ({pack.model_fingerprint}) in "
                                f"{pack.precision}, checked in {bundle.cfg.dtype}"))
        except FingerprintMismatch as exc:
            built = pack.attrs.get("model_source")
            checks.append(Check("compatibility", False, str(exc), remedy=(
                f"validate with the model that built it (--model {built}), or " if built else "")
                + f"rebuild the pack for this model: {_rebuild(pack, bundle.source)}"))
            bundle = None
    checks += coverage(pack, th)
    if bundle is not None:
        checks.append(fidelity(pack, bundle, th))
    return ValidationReport(str(url), checks)


def validate_unit(cache: dict, url: str, model: str, dtype: str, thresholds: dict, storage_options: dict | None = None,
                  config: str | None = None, tokenizer: str | None = None, lerobot_version: str | None = None) -> dict:
    """`validate` as a unit (builders/units.py): the model loads once per worker → the report's dict."""
    from builders.units import worker_bundle

    bundle = worker_bundle(cache, model, dtype, config, tokenizer, lerobot_version)
    return validate(url, bundle, Thresholds(**thresholds), storage_options).as_dict()
