"""X-VLA through the toolchain: a LeRobot XVLAPolicy checkpoint as `--model DIR` for build-pack, inspect,
validate, profile and serve; X-VLA packs (compact inputs, the model-family attribute and its refusal);
the cached denoising loop served from a pack, exact at ratio 1."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from builders.build_pack import build_pack
from builders.record import RecordSettings, record
from rmuscle_cli.main import app
from runtime.deploy import CachedPolicy, DeployConfig, Engine
from runtime.errors import BadInputError
from runtime.observation import Observation
from runtime.pack import FamilyMismatch, open_pack
from runtime.xvla.family import FAMILY as XVLA_FAMILY

XVLA, XVLA_SCHEMA = XVLA_FAMILY.name, XVLA_FAMILY.pack_schema
from runtime.policy import DensePolicy, embedded_bundle, load_bundle
from runtime.ratios import PRESETS, Ratios
from tests.conftest import expert_pack, xvla_checkpoint

ROOT = Path(__file__).resolve().parents[2]
cli = CliRunner()


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    d = tmp_path_factory.mktemp("xvla_pipeline")
    ckpt = xvla_checkpoint(d / "ckpt", domain_id=2)
    record(d / "eps", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=4, n_action_steps=5,
                                     max_steps=60))
    build_pack(d / "eps", str(d / "pack.zarr"), model=str(ckpt))
    return d, ckpt, open_pack(d / "pack.zarr")


def _obs(pack_dir: Path, bundle, episode: int, k: int) -> Observation:
    from builders.episodes import load_calls

    calls = [c for c in load_calls(pack_dir / "eps", spec=bundle.spec, call_every=bundle.call_every).calls
             if c.episode == episode]
    c = calls[k]
    return Observation(c.images, c.state, c.task)


def test_checkpoint_loads_as_a_bundle_with_its_tokenizer_domain_and_cameras(station):
    _, ckpt, _ = station
    b = load_bundle(str(ckpt))
    assert b.family == XVLA and b.spec.cameras == ("cam_high", "cam_wrist") and b.spec.state_dim == 14
    assert b.action_dim == 14 and b.meta["domain_id"] == 2  # from policy_preprocessor.json's xvla_add_domain_id
    out = DensePolicy(b).infer(_obs(station[0], b, 0, 0))
    assert out["actions"].shape == (b.cfg.chunk_size, 14) and np.all(np.isfinite(out["actions"]))
    timing = out["policy_timing"]  # the cached policy's keys: Florence-2 is vit_ms, as the harness reads it
    assert {"vit_ms", "prefill_ms", "denoise_ms", "infer_ms"} <= set(timing) and timing["vit_ms"] > 0
    with pytest.raises(BadInputError, match="drop --config"):
        load_bundle(str(ckpt), config="tiny")


def test_checkpoint_without_a_tokenizer_is_refused_naming_the_flag(station, tmp_path):
    import shutil

    _, ckpt, _ = station
    bare = tmp_path / "bare"
    shutil.copytree(ckpt, bare)
    (bare / "tokenizer.json").unlink()
    r = cli.invoke(app, ["build-pack", str(station[0] / "eps"), "--model", str(bare), "--out", str(tmp_path / "p.zarr")])
    assert r.exit_code == 2 and "--tokenizer PATH" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert load_bundle(str(bare), tokenizer=str(ckpt / "tokenizer.json")).family == XVLA  # the flag is the fix


def test_build_pack_writes_compact_xvla_entries_with_its_family(station):
    _, _, pack = station
    assert pack.family == XVLA and set(pack.attrs["manifest"]) == set(XVLA_SCHEMA)
    sizes, cfg = pack.attrs["sizes"], pack.model_config
    rows = sizes["context_rows"]
    assert pack.group["entries/features"].shape == (pack.num_entries, rows, cfg.projection_dim)
    assert 0 < sizes["vlm_rows"] < rows and sizes["proprio_dim"] == cfg.dim_proprio
    assert np.all(pack.array("entries/domain") == 2)
    compact = pack.compact_inputs(0)
    assert compact.vlm_features.shape[0] == sizes["vlm_rows"] and compact.noise.shape[0] == cfg.chunk_size
    assert torch.equal(compact.noise, pack.compact_inputs(0).noise)  # the reference's x1, again from its seed
    # a reconstructed entry is what the replay of the reference's loop holds; the pack stores far less
    entry = pack.reconstruct(load_bundle(str(station[1])).model, 0)
    assert entry.nbytes() == pytest.approx(pack.entry_nbytes(4), rel=0.05)
    assert pack.nbytes_stored() / pack.num_entries < entry.nbytes() / 10


def test_served_cached_loop_is_the_dense_call_at_ratio_one(station, tmp_path):
    d, ckpt, _ = station
    build_pack(d / "eps", str(tmp_path / "full.zarr"), model=str(ckpt), ratios=Ratios(1.0, 1.0))
    b = load_bundle(str(ckpt))
    policy = CachedPolicy(b, [open_pack(tmp_path / "full.zarr")], DeployConfig())
    policy.warm()
    obs = _obs(d, b, 1, 0)
    out = policy.infer(obs, episode_start=True)
    dense = DensePolicy(b).infer(obs)  # the same seed: the same x1
    r = out["rmuscle"]
    assert r["hit"] and r["pack"] == "bottle_to_pad@v1" and r["visual_rows"] > 0
    assert r["rows_recomputed"] == [r["visual_rows"]] * b.cfg.depth and r["neurons_used"] == [b.cfg.mlp_dim] * b.cfg.depth
    np.testing.assert_allclose(out["actions"], dense["actions"], atol=1e-5)


def test_default_ratios_recompute_a_share_of_rows_and_neurons(station):
    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    policy = CachedPolicy(b, [pack], DeployConfig(PRESETS["default"]))
    policy.warm()
    out = policy.infer(_obs(d, b, 2, 0), episode_start=True)["rmuscle"]
    V = out["visual_rows"]
    assert out["hit"] and out["fallback"] is None
    assert out["rows_recomputed"] == [int(np.ceil(0.4 * V))] * b.cfg.depth
    assert out["neurons_used"] == [int(np.ceil(0.5 * b.cfg.mlp_dim))] * b.cfg.depth


def test_a_pi05_pack_offered_to_xvla_is_refused_in_one_line(station, tmp_path):
    d, ckpt, xpack = station
    pi_pack = expert_pack(tmp_path, episodes_per_region=1)
    assert pi_pack.attrs["model_family"] == "pi05" == pi_pack.family and xpack.attrs["model_family"] == XVLA
    with pytest.raises(FamilyMismatch, match="π0.5 pack.*X-VLA; build a pack for it"):
        Engine(load_bundle(str(ckpt)), DeployConfig(), [pi_pack])
    with pytest.raises(FamilyMismatch, match="X-VLA pack.*π0.5"):
        Engine(embedded_bundle(), DeployConfig(), [xpack])
    r = cli.invoke(app, ["validate", str(tmp_path / "pack.zarr"), "--model", str(ckpt), "--json"])
    checks = {c["name"]: c for c in json.loads(r.stdout)["checks"]}
    assert r.exit_code == 1 and not checks["compatibility"]["ok"] and "π0.5 pack" in checks["compatibility"]["detail"]
    with pytest.raises(BadInputError, match="--base .*X-VLA pack"):
        build_pack(d / "eps", str(tmp_path / "v2.zarr"), base=str(d / "pack.zarr"))


def test_inspect_of_either_familys_pack_imports_no_torch(station):
    """inspect of an X-VLA pack took 14 s: it imported torch to size an entry. Entry sizes are the families'
    torch-free config arithmetic now, for π0.5's packs as for X-VLA's."""
    import sys

    d, _, _ = station
    code = ("import sys; from rmuscle_cli.main import app\n"
            "try:\n    app(['inspect', sys.argv[1], '--json'])\nexcept SystemExit as e:\n    assert not e.code, e.code\n"
            "print([m for m in ('torch', 'transformers', 'lerobot') if m in sys.modules], file=sys.stderr)")
    pi05 = expert_pack(d / "pi05_for_inspect", episodes_per_region=1)
    for pack in (d / "pack.zarr", pi05.url):
        r = subprocess.run([sys.executable, "-c", code, str(pack)], capture_output=True, text=True, timeout=120,
                           env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])})
        assert r.returncode == 0 and r.stderr.strip().splitlines()[-1] == "[]", (pack, r.stderr[-500:])
        assert json.loads(r.stdout)["entries"] > 0


def test_inspect_and_validate_an_xvla_pack(station):
    d, ckpt, _ = station
    r = cli.invoke(app, ["inspect", str(d / "pack.zarr"), "--json"])
    s = json.loads(r.stdout)
    assert r.exit_code == 0 and s["model_family"] == XVLA and s["feature_layer"] is None
    assert s["entry_bytes_reconstructed_fp32"] > s["bytes_per_entry"]
    r = cli.invoke(app, ["inspect", str(d / "pack.zarr")])
    assert r.exit_code == 0 and "xvla" in r.stdout
    r = cli.invoke(app, ["validate", str(d / "pack.zarr"), "--model", str(ckpt), "--json"])
    report = json.loads(r.stdout)
    checks = {c["name"]: c for c in report["checks"]}
    assert checks["integrity"]["ok"] and checks["compatibility"]["ok"]
    fid = checks["fidelity"]["data"]
    assert fid["consistency"] == {"proprio_match": 1.0, "domain_match": 1.0, "histories_match": 1.0}
    assert 0 < fid["token_coverage"] <= 1 and 0 < fid["neuron_coverage"] <= 1 and fid["calls"] > 0


def test_validate_catches_entries_of_another_domain(station, tmp_path):
    import shutil

    import zarr

    d, ckpt, _ = station
    shutil.copytree(d / "pack.zarr", tmp_path / "p.zarr")
    from profiling.validate import Thresholds, fidelity

    pack = open_pack(tmp_path / "p.zarr")
    b = load_bundle(str(ckpt))
    b.meta["domain_id"] = 1  # the checkpoint now says another domain than the entries were built for
    check = fidelity(pack, b, Thresholds(fidelity_calls=2))
    assert not check.ok and "another domain id" in check.detail
    g = zarr.open_group(str(tmp_path / "p.zarr"), mode="r+")
    g["entries/domain"][0] = 99  # beyond the model's domains
    assert any("entries/domain" in p for p in open_pack(tmp_path / "p.zarr").check_values())


def test_profile_gives_xvla_coverage_curves_and_a_ratio_choice(station):
    from profiling.profile import profile

    d, ckpt, _ = station
    out = profile(d / "eps", model=str(ckpt), max_calls=16, fidelity_calls=2)
    b = load_bundle(str(ckpt))
    assert out["calls"] == 16 and out["pairs"] > 0
    assert len(out["token_coverage"]["per_layer"]) == (b.cfg.depth - 1) * b.cfg.num_steps  # (block ≥ 1, step) pairs
    curve = out["token_coverage"]["mean"]["input_ranked"]
    assert all(a <= b + 1e-9 for a, b in zip(curve, curve[1:])) and curve[-1] == pytest.approx(1.0)
    assert 0 < out["rho_p"] <= 1 and 0 < out["rho_n"] <= 1 and out["choice"]["ok"] in (True, False)
    # the profile names the checkpoint as a fresh load does, though profiling installed the cache wrappers
    # (which rename mlp.fc1 to mlp.inner.fc1): build-pack --profile used to refuse it
    assert out["model_fingerprint"] == b.fingerprint()


def test_the_fingerprint_is_the_checkpoints_whatever_runs_it(station, tmp_path):
    from runtime.family import runner_for

    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    fp = b.fingerprint()
    runner_for(b)  # the cached loop's wrappers
    CachedPolicy(b, [pack], DeployConfig(PRESETS["default"])).close()
    assert load_bundle(str(ckpt)).fingerprint() == fp == load_bundle(str(ckpt), dtype="bfloat16").fingerprint()
    assert xvla_checkpoint(tmp_path / "other", seed=1).is_dir()
    assert load_bundle(str(tmp_path / "other")).fingerprint() != fp  # other weights, another model


def test_unmodified_openpi_client_drives_an_xvla_server(station, client_python):
    from runtime.server import BackgroundServer, ServerConfig, build_server

    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    srv = build_server(b, [pack], DeployConfig(PRESETS["default"]), ServerConfig(port=0))
    with BackgroundServer(srv) as bg:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        r = subprocess.run([str(client_python), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1",
                            str(bg.server.bound_port), "bottle_to_pad", "2"], capture_output=True, text=True, timeout=300,
                           env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["calls"] >= 2 and out["shapes"] == [[b.cfg.chunk_size, 14]]
    assert any(ref is not None for ref in out["refs"])  # served from the X-VLA pack


def test_baselines_run_on_xvla_in_the_same_harness(station):
    from profiling.baselines import DPCacheSteps, METHODS, NirvanaPolicy, make_policy

    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    obs = [_obs(d, b, 3, k) for k in range(2)]  # episode 3 is in the pack: its own calls are references
    run = lambda p: np.stack([p.infer(o, episode_start=(k == 0))["actions"] for k, o in enumerate(obs)])  # noqa: E731
    vanilla = run(make_policy("vanilla", b))
    for method in (m for m in METHODS if m != "rmuscle_slow"):  # slow needs a pack built at its ρn
        out = run(make_policy(method, b, pack))
        assert out.shape == (2, b.cfg.chunk_size, 14) and np.all(np.isfinite(out)), method
    nirvana = NirvanaPolicy(b, pack)
    assert nirvana.skip == 4  # the paper's X-VLA prefix
    # resuming from a reference that is this very call (same context, same noise) is the dense loop
    np.testing.assert_allclose(run(nirvana), vanilla, atol=1e-5)
    every_step = DensePolicy(b, step_hook=DPCacheSteps(range(b.cfg.num_steps)))
    np.testing.assert_allclose(run(every_step), vanilla, atol=1e-6)
    assert np.abs(run(make_policy("dp_cache", b)) - vanilla).max() > 1e-6  # skipped steps reuse a prediction


def test_default_with_step_skipping_skips_on_hits_only_and_pi05_refuses_it(station):
    from profiling.baselines import ABLATIONS, METHODS, default_methods, make_policy
    from runtime.errors import ConfigError
    from runtime.pi05.family import FAMILY as PI05_FAMILY

    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    policy = make_policy("rmuscle_default_skip", b, pack)
    first = policy.infer(_obs(d, b, 3, 0), episode_start=True)
    r = first["rmuscle"]
    assert r["hit"] and len(r["steps_skipped"]) == 4 and not {0, 5} & set(r["steps_skipped"])
    assert np.all(np.isfinite(first["actions"]))
    plain = make_policy("rmuscle_default", b, pack).infer(_obs(d, b, 3, 0), episode_start=True)
    assert plain["rmuscle"]["steps_skipped"] == [] and not np.array_equal(plain["actions"], first["actions"])
    dense = CachedPolicy(b, [], DeployConfig(PRESETS["default"], skip_steps=4)).infer(_obs(d, b, 3, 0), True)
    assert not dense["rmuscle"]["hit"] and dense["rmuscle"]["steps_skipped"] == []  # a miss runs every step
    assert "rmuscle_default_skip" in default_methods(XVLA_FAMILY)
    assert default_methods(PI05_FAMILY) == METHODS + tuple(m for m in ABLATIONS if m != "rmuscle_default_skip")
    with pytest.raises(ConfigError, match=r"^skip_steps 4: π0.5 entries hold no per-step predictions"):
        Engine(embedded_bundle(), DeployConfig(PRESETS["default"], skip_steps=4))
    r = cli.invoke(app, ["serve", "--dense", "--skip-steps", "2", "--port", "0"])  # the embedded π0.5
    assert r.exit_code == 2 and "skip_steps 2: π0.5 entries" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_xvla_calibration_times_both_caches_and_a_slower_cache_runs_dense(station, monkeypatch):
    from runtime.caches import Calibration, PhaseCheck
    from runtime.xvla.runner import XVLARunner

    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    real = XVLARunner(b).calibrate(PRESETS["default"], pack)
    assert real.context.cached_ms > 0 and real.action.dense_ms > 0
    monkeypatch.setattr(XVLARunner, "calibrate", lambda self, ratios, pack: Calibration(
        ratios, PhaseCheck(cached_ms=3.0, dense_ms=1.0), PhaseCheck(cached_ms=0.5, dense_ms=1.0)))
    policy = CachedPolicy(b, [pack], DeployConfig(PRESETS["default"], calibrate="on"))
    policy.warm()
    out = policy.infer(_obs(d, b, 0, 1), episode_start=True)["rmuscle"]
    assert out["hit"] and out["caches_off"] == ["context"]
    assert out["rows_recomputed"] == [out["visual_rows"]] * b.cfg.depth  # context rows dense ...
    assert out["neurons_used"] == [int(np.ceil(0.5 * b.cfg.mlp_dim))] * b.cfg.depth  # ... the action cache on


def test_record_and_cluster_take_an_xvla_checkpoint(station, tmp_path):
    d, ckpt, pack = station
    r = cli.invoke(app, ["record", "--task", "bottle_to_pad", "--policy", str(ckpt), "--episodes-per-region", "1",
                         "--regions", "1", "--out", str(tmp_path / "run"), "--json"])
    assert r.exit_code == 0, r.stderr
    meta = json.loads((tmp_path / "run" / "meta" / "rmuscle.json").read_text())
    b = load_bundle(str(ckpt))
    assert meta["settings"]["cameras"] == ["cam_high", "cam_wrist"] and meta["settings"]["image_size"] == 64 == b.cfg.image_size
    assert meta["settings"]["n_action_steps"] == b.cfg.chunk_size  # a chunk per call
    r = cli.invoke(app, ["cluster", str(d / "eps"), "--model", str(ckpt), "--k", "2", "--json"])
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["k"] == 2 and out["features"] == "model" and sum(c["size"] for c in out["clusters"]) == out["calls"] > 0


def test_the_embedded_xvla_ships_within_its_rule_and_acts(tmp_path, monkeypatch):
    import runtime.policy as policy
    from runtime.errors import CheckpointError

    b = load_bundle(policy.EMBEDDED_XVLA)
    assert b.family == XVLA and b.source == policy.EMBEDDED_XVLA and b.spec.cameras == ("cam_high", "cam_wrist")
    where = XVLA_FAMILY.embedded_dir
    assert (where / "model.safetensors").stat().st_size <= 20 << 20
    card = json.loads((where / "training.json").read_text())
    from runtime.pi05.family import FAMILY as PI05_FAMILY

    pi05 = json.loads((PI05_FAMILY.embedded_dir / "training.json").read_text())
    mean = lambda d: sum(d.values()) / len(d)  # noqa: E731
    assert mean(card["dense_success"]) >= mean(pi05["dense_success"]) - 0.10  # shipped within 10 points of π0.5's
    from runtime.observation import fake_observation

    out = DensePolicy(b).infer(fake_observation(b.spec, np.random.default_rng(0)))
    assert out["actions"].shape == (b.cfg.chunk_size, 14) and np.all(np.isfinite(out["actions"]))
    monkeypatch.setattr(XVLA_FAMILY, "embedded_dir", tmp_path)  # a broken install is refused, not replaced
    with pytest.raises(CheckpointError, match="weights are missing .* reinstall rMuscle"):
        load_bundle(policy.EMBEDDED_XVLA)


@pytest.mark.parametrize("fault", ["noise_seed", "vlm_rows"])
def test_xvla_pack_attributes_a_range_can_catch_are_refused(station, tmp_path, fault):
    """Issue 32: a changed noise_seed (actions 0.087 away) and sizes.vlm_rows 1 (0.11) were served silently."""
    import shutil

    from runtime.errors import RMuscleError
    from tests.builders.test_pack_faults import _rewrite, _sizes

    _, ckpt, pack = station
    bad = tmp_path / "bad.zarr"
    shutil.copytree(pack.url, bad)
    if fault == "noise_seed":
        _rewrite(bad, "entries/noise_seed", lambda a: np.concatenate([a[:1] + 3, a[1:]]))
        with pytest.raises(RMuscleError, match="entries/noise_seed: not its episode's seed and its step"):
            Engine(load_bundle(str(ckpt)), DeployConfig(), [open_pack(bad)])
    else:
        _sizes(bad, vlm_rows=1)
        with pytest.raises(RMuscleError, match="sizes.vlm_rows 1 and context_rows"):
            open_pack(bad)
