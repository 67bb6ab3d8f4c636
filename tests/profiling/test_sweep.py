"""The evaluation's statistics: the paired comparison on the same seeded episodes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binomtest

from profiling.evaluate import pooled
from profiling.sweep import mcnemar


@pytest.mark.parametrize("seed", range(5))
def test_mcnemar_counts_discordant_pairs_and_matches_the_exact_binomial_test(seed):
    rng = np.random.default_rng(seed)
    ref, mine = list(rng.random(60) < 0.8), list(rng.random(60) < 0.65)
    r = mcnemar(ref, mine)
    assert r["lost"] == sum(a and not b for a, b in zip(ref, mine))
    assert r["gained"] == sum(b and not a for a, b in zip(ref, mine))
    n = r["lost"] + r["gained"]
    assert r["p_value"] == pytest.approx(binomtest(r["lost"], n, 0.5).pvalue)


def test_mcnemar_without_discordant_pairs_and_on_unequal_episodes():
    assert mcnemar([True, False], [True, False]) == {"lost": 0, "gained": 0, "both": 1, "p_value": 1.0}
    with pytest.raises(ValueError, match="same episodes"):
        mcnemar([True], [True, False])


def test_pooled_pairs_each_method_with_vanilla_over_every_family():
    def res(outcomes, calls=5.0):
        return {"episodes": len(outcomes), "success_rate": float(np.mean(outcomes)), "avg_calls": calls,
                "avg_calls_all": 6.0, "latency_ms": 1.0, "outcomes": outcomes}

    per_task = {"a": {"vanilla": res([True, True, False]), "m": res([False, True, True], 4.0)},
                "b": {"vanilla": res([True, True]), "m": res([True, False], 7.0)}}
    out = pooled(per_task)
    assert out["m"]["vs_vanilla"]["lost"] == 2 and out["m"]["vs_vanilla"]["gained"] == 1
    assert "vs_vanilla" not in out["vanilla"]
    assert out["m"]["success_rate"] == pytest.approx(3 / 5)
    assert out["m"]["avg_calls"] == pytest.approx((2 * 4.0 + 1 * 7.0) / 3)  # per successful episode, as the paper
    assert out["m"]["avg_calls_all"] == 6.0


def test_reference_pack_records_the_asked_episodes_per_region(tmp_path):
    """`evaluate.py --refs-per-region`: the sixth session's larger packs (6 per region) changed nothing."""
    from profiling.evaluate import reference_pack
    from runtime.pack import open_pack
    from runtime.policy import load_bundle

    pack = open_pack(reference_pack("stack_blocks", load_bundle("embedded"), tmp_path, episodes_per_region=1))
    assert len(np.unique(pack.array("entries/episode"))) == 4
    assert sorted(np.unique(pack.array("entries/region"))) == [0, 1, 2, 3]


def test_episodes_take_the_drivers_calibration_and_never_time_their_own(tmp_path, monkeypatch):
    """bf16 turns a cache off by timing it: a run's episodes (on any worker) take the one decision its driver
    measured, so no two episodes of a run decide it apart; float32 does not calibrate at all."""
    from profiling.baselines import make_policy
    from profiling.evaluate import reference_pack
    from profiling.sweep import calibrations, episode
    from runtime.caches import Calibration
    from runtime.pack import open_pack
    from runtime.pi05.runner import Pi05Runner
    from runtime.policy import load_bundle

    bundle = load_bundle("embedded", dtype="bfloat16")
    pack = open_pack(reference_pack("bottle_to_pad", bundle, tmp_path, episodes_per_region=1))
    measured = calibrations(bundle, pack, ("vanilla", "rmuscle_default"))
    assert list(measured) == ["rmuscle_default"] and len(measured["rmuscle_default"]) == 1
    off = {"cached_ms": 2.0, "dense_ms": 1.0}
    forced = [{**measured["rmuscle_default"][0], "context": off, "action": off}]
    monkeypatch.setattr(Pi05Runner, "calibrate", lambda *a: pytest.fail("an episode timed its own calibration"))
    policy = make_policy("rmuscle_default", bundle, pack, deploy_overrides={"calibrated": tuple(forced)})
    try:
        assert list(policy.engine.calibrations.values()) == [Calibration.from_dict(forced[0])]
    finally:
        policy.close()
    ep = episode(bundle, pack, "bottle_to_pad", "rmuscle_default", 0, max_steps=30, calibrated=forced)
    assert ep["calls"] >= 1
    assert calibrations(load_bundle("embedded", dtype="float32"), pack, ("rmuscle_default",)) == {}
