"""Benchmark set-ups (the benchmarks themselves are never timed in tests)."""

from __future__ import annotations

import numpy as np

from builders.episodes import load_calls
from profiling.bench_pack import record_replay_episodes


def test_replayed_episodes_are_not_in_the_reference_dataset(tmp_path):
    refs, held = record_replay_episodes(tmp_path, calls_per_episode=4, held_out=2)
    ref_calls = load_calls(refs).calls
    assert len(held) == 2 and all(len(ep) >= 2 for ep in held)
    assert len({c.episode for c in ref_calls}) == 2
    for ep in held:  # not one replayed observation is a reference's (the pack would retrieve itself)
        for o in ep:
            assert not any(np.array_equal(o.images["cam_high"], c.images["cam_high"]) for c in ref_calls)
