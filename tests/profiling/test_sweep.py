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
