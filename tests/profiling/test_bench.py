"""Benchmark set-ups (the benchmarks themselves are never timed in tests)."""

from __future__ import annotations

import numpy as np
import pytest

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


def test_evaluation_gives_the_window_the_chunks_execution_time(tmp_path):
    """The simulated robot executes instantly: after each call the evaluation lets the policy's
    queued reconstructions finish, as a real robot's chunk execution would (before, the window
    of a slow reconstruction was still filling when the next call came)."""
    from builders.workstation import StationConfig, Workstation
    from profiling.baselines import make_policy
    from profiling.sweep import _Starting
    from builders.rollout import PolicyActor
    from runtime.policy import embedded_bundle
    from tests.conftest import expert_pack

    pack = expert_pack(tmp_path, episodes_per_region=1)
    bundle = embedded_bundle()
    policy = make_policy("rmuscle_default", bundle, pack, deploy_overrides={"t_avl_ms": 60_000})  # a slow robot
    try:
        station = Workstation(StationConfig(task="bottle_to_pad", image_size=bundle.cfg.vision.image_size,
                                            cameras=bundle.spec.cameras))
        actor = _Starting(PolicyActor(policy))
        actor.start(station, 0)
        _, info = actor.act(station.reset(0, 0), 0, bundle.cfg.chunk_size)
        store = next(iter(policy.engine.stores.values()))
        assert info["rmuscle"]["window"]["entering"]  # the call queued reconstructions ...
        assert not policy.engine.jobs and set(info["rmuscle"]["window"]["entering"]) <= set(store.ready)  # ... done
    finally:
        policy.close()


def test_cache_bench_runs_in_bf16_keeping_its_keys_and_flags_disturbed_runs():
    from profiling import bench_cache

    r = bench_cache.run(quick=True, config="tiny", dtype="bfloat16")
    assert r["dtype"] == "bfloat16" and r["lerobot_ms"] > 0 and 1 <= r["attempts"] <= bench_cache.MAX_ATTEMPTS
    for name in ("fast", "default", "slow"):
        p = r[name]
        for key in ("prefill_speedup", "prefill_bound", "denoise_speedup", "denoise_bound", "e2e_speedup",
                    "e2e_bound", "action_rel_l2", "gather_ms", "speedup_vs_lerobot", "calibration"):
            assert key in p, (name, key)
    # `disturbed` lists exactly the speedups more than 5 % above their bounds in the run reported
    over = {f"{n} {ph}" for n in ("fast", "default", "slow") for ph in ("prefill", "denoise", "e2e")
            if r[n][ph + "_speedup"] > bench_cache.DISTURBED * r[n][ph + "_bound"]}
    assert {" ".join(d.split()[:2]) for d in r["disturbed"]} == over


def test_a_benchmark_that_runs_no_model_runs_where_auto_is_bf16(monkeypatch, capsys):
    """Issue 31: a benchmark without a precision option refused `--dtype` resolving to bfloat16 (as `auto` does on a
    native-bf16 CPU); it runs, saying the precision it used."""
    import json

    from profiling import bench_env
    from profiling.bench import main

    monkeypatch.setenv("RMUSCLE_NATIVE_BF16", "1")
    monkeypatch.setattr(bench_env, "run", lambda quick=False: {"dtype": "none", "dtype_reason": "the workstation runs no model"})
    assert main(["env", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["dtype"] == "none"


def test_precision_bench_compares_both_models_in_both_precisions():
    from profiling import bench_precision

    r = bench_precision.run(quick=True, config="tiny")
    for k in ("ours_float32_ms", "ours_bfloat16_ms", "lerobot_float32_ms", "lerobot_bfloat16_ms"):
        assert r[k] > 0
    assert r["actions_gap_ours_vs_lerobot_fp32"] < 1e-4  # same weights in both models
    assert 0 < r["actions_gap_ours_fp32_bf16"]  # bf16 really ran
    assert r["actions_gap_ours_vs_lerobot_bf16"] <= r["actions_gap_lerobot_fp32_bf16"]
    assert r["auto_picks"] == "float32"  # the suite pins the detection off (tests/conftest.py)


def test_xvla_model_bench_compares_the_same_weights_with_lerobot():
    from profiling import bench_xvla

    r = bench_xvla.run(quick=True, config="xvla_tiny", kind="model", compile=False)
    assert r["actions_max_abs_diff"] < 1e-4  # LeRobot's weights loaded into ours
    for k in ("ours_ms", "ours_prefill_ms", "ours_denoise_ms", "lerobot_ms", "lerobot_prefill_ms", "lerobot_denoise_ms"):
        assert r[k] > 0, k
    assert 0 < r["ffn_share_denoise"] < 1 and r["kind"] == "model" and r["dtype"] == "float32"


def test_xvla_cache_bench_bounds_follow_the_work_the_ratios_leave():
    from profiling import bench_cache, bench_xvla

    r = bench_xvla.run(quick=True, config="xvla_tiny", kind="cache")
    fracs = [r[n]["work_fraction"] for n in ("fast", "default", "slow")]
    assert 0 < fracs[0] < fracs[1] < fracs[2] < 1
    for n in ("fast", "default", "slow"):
        p = r[n]
        assert p["denoise_bound"] == bench_cache.amdahl(r["block_share_denoise"], p["work_fraction"])
        assert 1 < p["e2e_bound"] < p["denoise_bound"]  # the encode is not cached
    skip = r["default_skip"]  # Default with 4 of the 10 steps skipped: the same per-step work on 6 steps
    assert len(skip["steps_skipped"]) == 4 and r["default"]["steps_skipped"] == []
    assert skip["denoise_bound"] > r["default"]["denoise_bound"] and skip["work_fraction"] > r["default"]["work_fraction"]
    assert skip["denoise_bound"] == bench_cache.amdahl(r["block_share_denoise"], skip["work_fraction"]) * 10 / 6
    over = {f"{n} {ph}" for n in ("fast", "default", "slow", "default_skip") for ph in ("denoise", "e2e")
            if r[n][ph + "_speedup"] > bench_cache.DISTURBED * r[n][ph + "_bound"]}
    assert {" ".join(d.split()[:2]) for d in r["disturbed"]} == over
    assert r["entry_compact_bytes"] < r["entry_reconstructed_bytes"]


def test_xvla_breakdown_parts_add_up_and_bound_each_reuse():
    from profiling import bench_xvla
    from profiling.bench_cache import amdahl

    r = bench_xvla.run(quick=True, config="xvla_tiny", kind="breakdown")
    d = r["denoise"]
    assert sum(v for k, v in d.items() if k != "blocks_ms") == pytest.approx(r["denoise_ms"])
    assert all(d[k] > 0 for k in ("norms_ms", "qkv_ms", "attention_core_ms", "proj_ms", "ffn_ms", "step_invariant_ms"))
    e = r["encode"]
    assert e["vision_ms"] + e["encoder_ms"] + e["other_ms"] == pytest.approx(r["encode_ms"])
    assert 0 < e["encoder_ffn_ms"] < e["encoder_ms"] and e["vision_ms"] > 0
    assert r["hoist_bound"] > 1 and r["denoise_unhoisted_ms"] > 0
    for b in r["bounds"].values():  # each reuse alone is bounded by both together
        assert 1 < b["denoise_action_cache"] < b["denoise_both"] and 1 < b["denoise_token_sparsity"] < b["denoise_both"]
        assert b["e2e_both"] < b["e2e_both_and_encode_cache"] <= amdahl(1.0, 1 / b["denoise_both"])
    assert r["bounds"]["fast"]["denoise_both"] > r["bounds"]["default"]["denoise_both"] > r["bounds"]["slow"]["denoise_both"]


def test_bench_config_option_picks_the_xvla_benchmarks():
    from profiling.bench import main

    with pytest.raises(SystemExit) as exc:
        main(["serve", "--config", "xvla_tiny"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["breakdown", "--config", "tiny"])  # π0.5 has no breakdown benchmark
    assert exc.value.code == 2


def test_depth_bench_times_one_dense_and_one_default_call_with_peak_rss():
    from profiling import bench_depth

    r = bench_depth.run(quick=True, config="tiny")
    assert r["dense_ms"] > 0 and r["default_ms"] > 0 and r["entry_bytes"] > 0
    assert r["peak_rss_gb"] >= r["rss_after_model_gb"] > 0 and r["rss_after_calls_gb"] > 0 and r["rss_model_resident_gb"] > 0
    assert 0 < r["action_rel_l2"] < 1  # Default really ran its caches, and stayed near dense


def test_e2e_on_metaworld_without_a_policy_trained_there_is_a_usage_error(capsys, monkeypatch):
    """The evaluation's refusal reached the user as a traceback; it is the one usage line, and --model is passed on.
    X-VLA ships no Meta-World policy (π0.5's is embedded-metaworld, the default there)."""
    import pytest

    from profiling import evaluate
    from profiling.bench import main

    with pytest.raises(SystemExit) as exc:
        main(["e2e", "--workstation", "metaworld", "--config", "xvla_bench", "--json"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "ships no X-VLA policy trained on metaworld; pass --model CKPT" in err
    with pytest.raises(SystemExit) as exc:
        main(["env", "--model", "x"])
    assert exc.value.code == 2 and "env has no --model option" in capsys.readouterr().err
    seen = {}
    monkeypatch.setattr(evaluate, "run", lambda quick=False, dtype="float32", workstation="synthetic", model=None:
                        seen.update(workstation=workstation, model=model) or {"methods": {}})
    assert main(["e2e", "--workstation", "metaworld", "--model", "/ckpt", "--json"]) == 0
    assert seen == {"workstation": "metaworld", "model": "/ckpt"}


def test_groot_bench_times_each_part_and_hoisting_is_exact(capsys):
    from profiling import bench_groot
    from profiling.bench import main

    r = bench_groot.run(quick=True, config="groot_tiny")
    assert r["vision_ms"] > 0 and r["llm_ms"] > 0 and r["denoise_ms"] > 0 and r["hoist_identical"]
    assert abs(r["prefill_ms"] + r["denoise_ms"] - r["call_ms"]) < 1e-6 and 0 < r["ffn_share_denoise"] < 1
    assert r["image_tokens"] == 2 * 81 and 0 < r["n16_estimate"]["denoise_share"] < 1
    ac = r["action_cache"]
    assert 1 < ac["fast"]["denoise_bound"] > ac["default"]["denoise_bound"] > ac["slow"]["denoise_bound"] > 1
    assert all(ac[m]["denoise_ms"] > 0 and ac[m]["action_rel_l2"] > 0 for m in ("fast", "default", "slow"))
    cc = r["context_cache"]
    assert cc["image_rows"] == 162 and 0 < cc["ffn_share_llm"] < 1
    assert cc["fast"]["llm_bound"] > cc["default"]["llm_bound"] > cc["slow"]["llm_bound"] > 1
    assert all(cc[m]["feature_rel_l2"] > 0 and 1 < r[m]["e2e_bound"] for m in ("fast", "default", "slow"))
    assert {"e2e_speedup", "denoise_speedup", "denoise_bound"} <= set(r["default"])  # the cache benches' keys
    assert main(["groot", "--quick", "--json", "--config", "groot_tiny"]) == 0
    import json
    assert json.loads(capsys.readouterr().out)["config"] == "groot_tiny"
