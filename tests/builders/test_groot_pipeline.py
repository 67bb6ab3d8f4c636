"""GR00T N1.6 through the toolchain (issue 37): an Isaac-GR00T checkpoint directory as `--model DIR` for record,
cluster, build-pack, inspect, validate, profile and serve; GR00T packs (compact inputs, the family and embodiment
attributes, the refusals across families); both caches served from a pack, exact at ratio 1; the baselines in the
same harness; `serve --record --learn` growing a GR00T pack."""

from __future__ import annotations

import json
import math
import os
import shutil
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
from runtime.errors import BadInputError, CheckpointError
from runtime.groot.family import FAMILY as GROOT
from runtime.observation import Observation
from runtime.pack import FamilyMismatch, open_pack
from runtime.policy import DensePolicy, embedded_bundle, load_bundle
from runtime.ratios import PRESETS, Ratios
from tests.conftest import expert_pack, groot_checkpoint

ROOT = Path(__file__).resolve().parents[2]
cli = CliRunner()


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    d = tmp_path_factory.mktemp("groot_pipeline")
    ckpt = groot_checkpoint(d / "ckpt")
    record(d / "eps", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=4, n_action_steps=5,
                                     max_steps=60))
    build_pack(d / "eps", str(d / "pack.zarr"), model=str(ckpt))
    return d, ckpt, open_pack(d / "pack.zarr")


def _obs(d: Path, bundle, episode: int, k: int) -> Observation:
    from builders.episodes import load_calls

    calls = [c for c in load_calls(d / "eps", spec=bundle.spec, call_every=bundle.call_every).calls
             if c.episode == episode]
    return Observation(calls[k].images, calls[k].state, calls[k].task)


def test_an_isaac_checkpoint_loads_as_a_bundle_of_its_one_embodiment(station, tmp_path):
    d, ckpt, _ = station
    b = load_bundle(str(ckpt))
    assert b.family == "groot" and b.spec.cameras == ("cam_high", "cam_wrist") and b.spec.state_dim == 14
    assert b.action_dim == 14 and b.meta["embodiment"] == "new_embodiment" and b.call_every == b.cfg.action_horizon
    out = DensePolicy(b).infer(_obs(d, b, 0, 0))
    assert out["actions"].shape == (b.cfg.action_horizon, 14) and np.all(np.isfinite(out["actions"]))
    assert np.all(np.abs(out["actions"]) <= 1.0 + 1e-6)  # unnormalised within the unit quantiles it was made with
    assert {"vit_ms", "prefill_ms", "denoise_ms", "infer_ms"} <= set(out["policy_timing"])
    with pytest.raises(BadInputError, match="drop --config"):
        load_bundle(str(ckpt), config="tiny")
    two = tmp_path / "two"
    shutil.copytree(ckpt, two)
    conf = json.loads((two / "processor_config.json").read_text())
    kw = conf["processor_kwargs"]
    kw["modality_configs"]["gr1"] = kw["modality_configs"]["new_embodiment"]
    (two / "processor_config.json").write_text(json.dumps(conf))
    stats = json.loads((two / "statistics.json").read_text())
    (two / "statistics.json").write_text(json.dumps({**stats, "gr1": stats["new_embodiment"]}))
    with pytest.raises(CheckpointError, match=r"configures 2 embodiments \(gr1, new_embodiment\); rMuscle serves one"):
        load_bundle(str(two))
    r = cli.invoke(app, ["inspect", str(d / "pack.zarr"), "--json"])  # a torch-free path sees the family too
    assert r.exit_code == 0 and json.loads(r.stdout)["model_family"] == "groot"


def test_build_pack_writes_compact_groot_entries(station):
    _, ckpt, pack = station
    b = load_bundle(str(ckpt))
    assert pack.family == "groot" and set(pack.attrs["manifest"]) == set(GROOT.pack_schema)
    assert pack.attrs["embodiment"] == "new_embodiment"
    sizes, cfg = pack.attrs["sizes"], pack.model_config
    P = sizes["image_rows"]
    assert P == 2 * (b.spec.image_size // 28) ** 2  # two cameras, 2 × 2 unshuffled patches of 14 pixels
    assert pack.group["entries/features"].shape == (pack.num_entries, P, cfg.backbone_embedding_dim)
    assert np.all(pack.array("entries/embodiment") == b.meta["embodiment_id"])
    compact = pack.compact_inputs(0)
    assert compact.image_rows.shape == (P, cfg.backbone_embedding_dim) and compact.noise.shape[0] == cfg.action_horizon
    assert torch.equal(compact.noise, pack.compact_inputs(0).noise)  # the reference's x0, again from its seed
    entry = pack.reconstruct(b.model, 0)
    assert entry.nbytes() == pack.entry_nbytes(4)
    assert pack.nbytes_stored() / pack.num_entries < entry.nbytes() / 4


def test_served_groot_is_the_dense_call_at_ratio_one_and_shares_rows_at_default(station, tmp_path):
    d, ckpt, pack = station
    build_pack(d / "eps", str(tmp_path / "full.zarr"), model=str(ckpt), ratios=Ratios(1.0, 1.0))
    b = load_bundle(str(ckpt))
    obs = _obs(d, b, 1, 0)
    dense = DensePolicy(b).infer(obs)  # the same seed: the same x0
    policy = CachedPolicy(b, [open_pack(tmp_path / "full.zarr")], DeployConfig())
    policy.warm()
    out = policy.infer(obs, episode_start=True)
    r, cfg = out["rmuscle"], b.cfg
    assert r["hit"] and r["pack"] == "bottle_to_pad@v1" and r["visual_rows"] == pack.attrs["sizes"]["image_rows"]
    assert r["neurons_used"] == [cfg.mlp_dim] * cfg.num_layers
    np.testing.assert_allclose(out["actions"], dense["actions"], atol=1e-5)
    policy = CachedPolicy(b, [pack], DeployConfig(PRESETS["default"]))
    policy.warm()
    r = policy.infer(_obs(d, b, 2, 0), episode_start=True)["rmuscle"]
    text = r["rows_recomputed"][0] - math.ceil(0.4 * r["visual_rows"])  # every text row, the drifted image rows
    assert r["hit"] and text > 0 and r["rows_recomputed"] == [text + math.ceil(0.4 * r["visual_rows"])] * cfg.llm_layers
    assert r["neurons_used"] == [math.ceil(0.5 * cfg.mlp_dim)] * cfg.num_layers


def test_packs_of_other_families_are_refused_either_way(station, tmp_path):
    d, ckpt, gpack = station
    pi_pack = expert_pack(tmp_path, episodes_per_region=1)
    with pytest.raises(FamilyMismatch, match="π0.5 pack.*GR00T N1.6; build a pack for it"):
        Engine(load_bundle(str(ckpt)), DeployConfig(), [pi_pack])
    with pytest.raises(FamilyMismatch, match="GR00T N1.6 pack.*π0.5"):
        Engine(embedded_bundle(), DeployConfig(), [gpack])


def test_inspect_and_validate_a_groot_pack(station):
    d, ckpt, _ = station
    r = cli.invoke(app, ["inspect", str(d / "pack.zarr")])
    assert r.exit_code == 0 and "groot" in r.stdout
    r = cli.invoke(app, ["validate", str(d / "pack.zarr"), "--model", str(ckpt), "--json"])
    checks = {c["name"]: c for c in json.loads(r.stdout)["checks"]}
    assert checks["integrity"]["ok"] and checks["compatibility"]["ok"], r.stdout
    fid = checks["fidelity"]["data"]
    assert fid["consistency"] == {"state_match": 1.0, "embodiment_match": 1.0, "histories_match": 1.0}
    assert 0 < fid["token_coverage"] <= 1 and 0 < fid["neuron_coverage"] <= 1 and fid["calls"] > 0


def test_validate_catches_entries_of_another_embodiment(station, tmp_path):
    import zarr

    from profiling.validate import Thresholds, fidelity

    d, ckpt, _ = station
    shutil.copytree(d / "pack.zarr", tmp_path / "p.zarr")
    b = load_bundle(str(ckpt))
    b.meta["embodiment_id"] = 0  # the checkpoint now says another projector than the entries were built for
    check = fidelity(open_pack(tmp_path / "p.zarr"), b, Thresholds(fidelity_calls=2))
    assert not check.ok and "another embodiment" in check.detail
    zarr.open_group(str(tmp_path / "p.zarr"), mode="r+")["entries/embodiment"][0] = 99  # beyond the projectors
    assert any("entries/embodiment" in p for p in open_pack(tmp_path / "p.zarr").check_values())


def test_profile_gives_groot_coverage_per_qwen3_layer(station):
    from profiling.profile import profile

    d, ckpt, _ = station
    out = profile(d / "eps", model=str(ckpt), max_calls=12, fidelity_calls=2)
    b = load_bundle(str(ckpt))
    assert out["calls"] == 12 and out["pairs"] > 0
    assert len(out["token_coverage"]["per_layer"]) == b.cfg.llm_layers
    curve = out["token_coverage"]["mean"]["input_ranked"]
    assert all(a <= c + 1e-9 for a, c in zip(curve, curve[1:])) and curve[-1] == pytest.approx(1.0)
    assert out["model_fingerprint"] == b.fingerprint()


def test_unmodified_openpi_client_drives_a_groot_server_told_its_embodiment(station, client_python):
    from runtime.server import BackgroundServer, ServerConfig, build_server

    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    srv = build_server(b, [pack], DeployConfig(PRESETS["default"]), ServerConfig(port=0))
    assert srv.metadata()["embodiment"] == {"tag": "new_embodiment", "id": b.meta["embodiment_id"]}
    assert srv.metadata()["model_family"] == "groot"
    with BackgroundServer(srv) as bg:
        r = subprocess.run([str(client_python), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1",
                            str(bg.server.bound_port), "bottle_to_pad", "2"], capture_output=True, text=True, timeout=300,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["calls"] >= 2 and out["shapes"] == [[b.cfg.action_horizon, 14]]
    assert any(ref is not None for ref in out["refs"])  # served from the GR00T pack


def test_baselines_run_on_groot_in_the_same_harness(station):
    from profiling.baselines import DPCacheSteps, METHODS, NirvanaPolicy, make_policy

    d, ckpt, pack = station
    b = load_bundle(str(ckpt))
    obs = [_obs(d, b, 3, k) for k in range(2)]  # episode 3 is in the pack: its own calls are references
    run = lambda p: np.stack([p.infer(o, episode_start=(k == 0))["actions"] for k, o in enumerate(obs)])  # noqa: E731
    vanilla = run(make_policy("vanilla", b))
    for method in (m for m in METHODS if m != "rmuscle_slow"):
        out = run(make_policy(method, b, pack))
        assert out.shape == (2, b.cfg.action_horizon, 14) and np.all(np.isfinite(out)), method
    nirvana = NirvanaPolicy(b, pack)
    assert nirvana.skip == 1  # the paper's GR00T prefix
    np.testing.assert_allclose(run(nirvana), vanilla, atol=1e-5)  # its reference is this very call
    every_step = DensePolicy(b, step_hook=DPCacheSteps(range(b.cfg.num_steps)))
    np.testing.assert_allclose(run(every_step), vanilla, atol=1e-6)


def test_calibration_times_both_groot_caches(station):
    from runtime.groot.runner import GrootRunner

    _, ckpt, pack = station
    cal = GrootRunner(load_bundle(str(ckpt))).calibrate(PRESETS["default"], pack)
    assert cal.context.cached_ms > 0 and cal.context.dense_ms > 0 and cal.action.cached_ms > 0


def test_record_and_cluster_take_a_groot_checkpoint(station, tmp_path):
    d, ckpt, _ = station
    r = cli.invoke(app, ["record", "--task", "bottle_to_pad", "--policy", str(ckpt), "--episodes-per-region", "1",
                         "--regions", "1", "--out", str(tmp_path / "run"), "--json"])
    assert r.exit_code == 0, r.stderr
    meta = json.loads((tmp_path / "run" / "meta" / "rmuscle.json").read_text())
    assert meta["settings"]["cameras"] == ["cam_high", "cam_wrist"]
    r = cli.invoke(app, ["cluster", str(d / "eps"), "--model", str(ckpt), "--k", "2", "--json"])
    assert r.exit_code == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["k"] == 2 and out["features"] == "model" and sum(c["size"] for c in out["clusters"]) == out["calls"] > 0


def test_training_lowers_the_groot_flow_loss_deterministically(station):
    from builders.train import collect_demos, quantile_stats, train
    from runtime.preprocess import Normalizer

    model = GROOT.new_model(GROOT.fitted_config("tiny", ("cam_high", "cam_wrist"), 14, 14, None), seed=0)
    demos = collect_demos(["bottle_to_pad"], 2, model.cfg.chunk_size, 56, ("cam_high", "cam_wrist"))
    stats = {"observation.state": quantile_stats(demos.state), "action": quantile_stats(demos.actions)}
    norm = Normalizer(stats, {"observation.state": "QUANTILES", "action": "QUANTILES"})
    runs = [train(GROOT.new_model(model.cfg, seed=0), demos, norm, GROOT.shipped_tokenizer(), steps=30, batch=8,
                  lr=3e-3) for _ in range(2)]
    np.testing.assert_allclose(runs[0].losses, runs[1].losses, rtol=1e-5)  # seeded batches, times and noise
    assert np.mean(runs[0].losses[-5:]) < np.mean(runs[0].losses[:5])


def test_groot_runs_in_bf16_dense_and_cached(station):
    """The default path in bf16 (`--dtype auto` on a CPU with native bf16): both caches and the dense call."""
    d, ckpt, pack = station
    b = load_bundle(str(ckpt), dtype="bfloat16")
    assert b.model.dtype == torch.bfloat16 and b.fingerprint() == load_bundle(str(ckpt)).fingerprint()
    obs = _obs(d, b, 2, 0)
    dense = DensePolicy(b).infer(obs)["actions"]
    fp32 = DensePolicy(load_bundle(str(ckpt))).infer(obs)["actions"]
    assert dense.dtype == np.float32 and np.abs(dense - fp32).max() < 0.1  # bf16 rounding, not another model
    policy = CachedPolicy(b, [pack], DeployConfig(PRESETS["default"]))
    policy.warm()
    out = policy.infer(obs, episode_start=True)
    assert out["rmuscle"]["hit"] and np.all(np.isfinite(out["actions"]))


def test_serve_record_and_learn_grow_a_groot_pack(station, tmp_path):
    """`serve --model GROOT --pack-dir DIR --record --learn`: the instruction runs dense, the episodes reported
    successful become a GR00T pack, later calls are served from it (success is reported by the robot: this random
    model's own outcomes do not matter here)."""
    from builders.rollout import PolicyActor, run_episode
    from builders.serving import ServeOptions, assemble
    from builders.workstation import StationConfig
    from runtime.client import WebsocketPolicy
    from runtime.server import BackgroundServer, ServerConfig

    _, ckpt, _ = station
    station_cfg = StationConfig(task="bottle_to_pad", image_size=56, cameras=("cam_high", "cam_wrist"), max_steps=40)
    (tmp_path / "packs").mkdir()
    events = []
    serving = assemble(ServeOptions(model=str(ckpt), pack_dir=tmp_path / "packs", record=tmp_path / "rec", learn=True),
                       ServerConfig(port=0), on_learn=events.append)

    def episode(url, seed):
        client = WebsocketPolicy(url)
        ep = run_episode(station_cfg, PolicyActor(client), seed, seed % 4, 8, keep_frames=False)
        client.end_episode(True)
        client.close()
        return ep

    with BackgroundServer(serving.server) as bg:
        first = [episode(bg.url, s) for s in (500, 501)]
        assert {i["rmuscle"]["fallback"] for ep in first for i in ep.call_info} == {"no pack serves this instruction"}
        serving.recorder.flush()
        assert serving.learner.idle.wait(300)
        assert [(e.version, e.ok) for e in events][:1] == [(1, True)], events
        later = episode(bg.url, 500)  # the same seed: its calls' references are in the pack
        assert {i["rmuscle"]["pack"] for i in later.call_info} == {"move_the_bottle_to_the_pad@v1"}
        assert any(i["rmuscle"]["hit"] for i in later.call_info)
    serving.close()
    assert open_pack(tmp_path / "packs" / "move_the_bottle_to_the_pad.v1.zarr").family == "groot"


def test_the_embedded_groot_ships_within_its_rule_and_acts():
    from runtime.observation import fake_observation
    from runtime.pi05.family import FAMILY as PI05_FAMILY
    from runtime.sources import EMBEDDED_GROOT

    b = load_bundle(EMBEDDED_GROOT)
    assert b.family == "groot" and b.source == EMBEDDED_GROOT and b.spec.cameras == ("cam_high", "cam_wrist")
    assert b.cfg.replace(name=GROOT.embedded_config) == GROOT.config(GROOT.embedded_config)  # its sizes, from its files
    assert b.meta["embodiment"] == "new_embodiment"
    assert (GROOT.embedded_dir / "model.safetensors").stat().st_size <= 20 << 20
    card = json.loads((GROOT.embedded_dir / "training.json").read_text())
    pi05 = json.loads((PI05_FAMILY.embedded_dir / "training.json").read_text())
    assert set(card["dense_success"]) == set(pi05["dense_success"])  # the same three task families
    out = DensePolicy(b).infer(fake_observation(b.spec, np.random.default_rng(0)))
    assert out["actions"].shape == (b.cfg.action_horizon, 14) and np.all(np.isfinite(out["actions"]))
