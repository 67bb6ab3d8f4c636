"""The Meta-World workstation (issue 36): LeRobot's conventions, seeded replay, the stateless expert's
chunks, recording into the same LeRobotDataset, the short path record → build-pack → serve one call, and
the refusals (no display without MUJOCO_GL, Meta-World missing, a dataset of another workstation)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from builders.metaworld_station import MT10, MetaWorldConfig, region_count, region_of, task_name
from builders.record import RecordSettings, record
from rmuscle_cli.main import app
from runtime.errors import BadInputError

pytestmark = pytest.mark.filterwarnings("ignore:Constant\\(s\\) may be too high")


def test_task_names_as_metaworld_spells_them_with_or_without_the_version():
    assert task_name("pick-place") == task_name("pick-place-v3") == "pick-place-v3"
    assert len(MT10) == 10 and all(task_name(t) == t for t in MT10)
    with pytest.raises(BadInputError, match="unknown Meta-World task 'pick'.*pick-place.*with or without -v3"):
        task_name("pick")


def test_a_seed_replays_bit_for_bit_and_fixes_its_region():
    cfg = MetaWorldConfig(task="pick-place", image_size=56)
    a, b = cfg.make(), cfg.make()
    try:
        oa, ob = a.reset(7), b.reset(7)
        assert np.array_equal(oa["images"]["corner2"], ob["images"]["corner2"]) and np.array_equal(oa["state"], ob["state"])
        assert oa["state"].shape == (4,) and oa["images"]["corner2"].shape == (56, 56, 3)
        assert oa["task"] == "Pick and place a puck to a goal"  # LeRobot's instruction for the task
        ea, eb = a.expert(), b.expert()
        for _ in range(15):
            a.step(ea.action())
            b.step(eb.action())
        assert np.array_equal(a.state, b.state)
        a.reset(8)  # another seed places the puck and the goal elsewhere
        assert not np.allclose(a._obs[4:7], b._obs[4:7]) and not np.allclose(a._obs[-3:], b._obs[-3:])
    finally:
        a.close()
        b.close()
    regions = {region_of("pick-place-v3", s) for s in range(40)}
    assert regions == set(range(region_count("pick-place-v3"))) == {0, 1, 2, 3}
    assert region_count("drawer-open-v3") == 2  # one randomised coordinate: two regions


def test_the_experts_chunk_is_what_it_does_closed_loop_and_leaves_the_scene_as_it_was():
    cfg = MetaWorldConfig(task="push", image_size=16)
    st, ref = cfg.make(), cfg.make()
    try:
        st.reset(3)
        ref.reset(3)
        before = st.render("corner2")
        chunk = st.expert().chunk(12)
        assert chunk.shape == (12, 4)
        assert np.array_equal(st.render("corner2"), before) and st.t == 0  # put back exactly
        expert = ref.expert()
        for a in chunk:
            assert np.array_equal(expert.action(), a)
            ref.advance(a)
    finally:
        st.close()
        ref.close()


def test_record_writes_the_same_dataset_and_the_short_path_serves_a_call_from_its_pack(tmp_path):
    from runtime.client import WebsocketPolicy
    from runtime.deploy import DeployConfig
    from runtime.observation import Observation
    from runtime.pack import open_pack
    from runtime.policy import load_bundle
    from runtime.ratios import PRESETS
    from runtime.server import BackgroundServer, ServerConfig, build_server

    runner = CliRunner()
    ds, ckpt, pack = tmp_path / "ds", tmp_path / "ckpt", tmp_path / "pack"
    r = runner.invoke(app, ["record", "--workstation", "metaworld", "--task", "pick-place", "--out", str(ds),
                            "--episodes-per-region", "1", "--regions", "2", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["task"] == "pick-place-v3" and out["recorded"] == 2 and out["successes"] == 2
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["fps"] == 80 and info["features"]["observation.state"]["shape"] == [4]
    assert info["features"]["observation.images.corner2"]["shape"] == [84, 84, 3]
    assert {"rmuscle.call", "rmuscle.region", "rmuscle.episode_seed", "rmuscle.success"} <= set(info["features"])

    r = runner.invoke(app, ["new-checkpoint", "--out", str(ckpt), "--cameras", "corner2", "--state-dim", "4",
                            "--image-size", "84", "--stats-from", str(ds), "--json"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["build-pack", str(ds), "--model", str(ckpt), "--out", str(pack), "--dtype", "float32",
                            "--json"])
    assert r.exit_code == 0, r.output
    p = open_pack(str(pack))
    assert p.num_entries > 0

    bundle = load_bundle(str(ckpt), dtype="float32")
    station = MetaWorldConfig(task="pick-place", image_size=84).make()
    seed = RecordSettings(task="pick-place", workstation="metaworld", episodes_per_region=1, regions=1).plan()[0][1]
    obs = station.reset(seed)  # an episode the pack holds: its first call is served from the pack
    station.close()
    srv = build_server(bundle, [p], DeployConfig(PRESETS["default"]), ServerConfig(port=0))
    with BackgroundServer(srv) as bg:
        client = WebsocketPolicy(f"ws://127.0.0.1:{bg.server.bound_port}")
        reply = client.infer(Observation(obs["images"], obs["state"], obs["task"]))
        client.close()
    assert reply["actions"].shape == (bundle.cfg.chunk_size, 4) and np.isfinite(reply["actions"]).all()
    assert reply["rmuscle"]["hit"] and reply["rmuscle"]["reference"] is not None  # served from the Meta-World pack


def test_a_metaworld_dataset_given_to_a_synthetic_model_is_refused_naming_both(tmp_path):
    ds = tmp_path / "ds"
    record(ds, RecordSettings(task="reach", workstation="metaworld", episodes_per_region=1, regions=1, image_size=56))
    r = CliRunner().invoke(app, ["build-pack", str(ds), "--model", "embedded", "--out", str(tmp_path / "pack")])
    assert r.exit_code == 2
    line = r.output.strip().splitlines()[-1]
    assert "recorded on the Meta-World workstation (reach-v3" in line and "the synthetic workstation's robot" in line
    r = CliRunner().invoke(app, ["record", "--workstation", "metaworld", "--task", "reach", "--policy", "embedded",
                                 "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "trained on the synthetic workstation, not on metaworld" in r.output


def test_no_display_without_mujoco_gl_and_a_missing_metaworld_are_refused_naming_the_fix(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(BadInputError, match="set MUJOCO_GL=egl"):
        MetaWorldConfig(task="reach").make()
    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setitem(sys.modules, "metaworld", None)  # as if it were not installed
    with pytest.raises(BadInputError, match=r"needs metaworld and mujoco .*pip install 'metaworld==3\.1\.1'"):
        MetaWorldConfig(task="reach").make()


def test_unknown_workstations_and_regions_are_refused():
    with pytest.raises(BadInputError, match="unknown workstation 'libero'; choose one of synthetic, metaworld"):
        RecordSettings(task="reach", workstation="libero")
    with pytest.raises(BadInputError, match="--regions must be in 1..2 for drawer-open-v3"):
        RecordSettings(task="drawer-open", workstation="metaworld", regions=3)


def test_clean_metaworld_demos_are_the_experts_episode_and_noisy_ones_leave_its_path():
    from builders.train import collect_demos

    clean = collect_demos(["reach"], 2, chunk=5, image_size=16, cameras=("corner2",), noise=0.0, workstation="metaworld")
    noisy = collect_demos(["reach"], 2, chunk=5, image_size=16, cameras=("corner2",), noise=0.35, workstation="metaworld")
    assert clean.instructions == ["Reach a goal position"] and clean.images["corner2"].shape[1:] == (16, 16, 3)
    assert clean.state.shape[1] == 4 and clean.actions.shape[1:] == (5, 4)
    st = MetaWorldConfig(task="reach", image_size=16).make()
    try:  # episode 0 is clean in both; episode 1's noise moves the arm off the expert's path
        st.reset(0)  # collect_demos' seed 0, task 0, episode 0
        n = 0
        expert = st.expert()
        while not st.success() and st.t < 250:
            st.advance(expert.action())
            n += 1
    finally:
        st.close()
    a = clean.actions[:n]
    assert np.array_equal(a[:-1, 1:], a[1:, :-1])  # a clean chunk is the rollout ahead
    assert np.array_equal(clean.state[:n], noisy.state[:n])
    assert not np.allclose(clean.state[n: n + 20], noisy.state[n: n + 20])


def test_train_embedded_trains_a_metaworld_policy_with_dagger_that_loads_and_acts(tmp_path):
    import os
    import subprocess
    from pathlib import Path

    from runtime.policy import DensePolicy, load_bundle
    from runtime.observation import Observation

    script = Path(__file__).resolve().parents[2] / "examples" / "train_embedded.py"
    env = {**os.environ, "PYTHONPATH": str(script.parents[1])}
    run = subprocess.run([sys.executable, str(script), "--workstation", "metaworld", "--tasks", "reach", "--episodes", "1",
                          "--batch", "4", "--steps", "4", "--stop-after", "4", "--dagger-rounds", "1",
                          "--dagger-episodes", "1", "--dagger-steps", "2", "--dagger-policy", "vanilla", "--image-size", "56",
                          "--eval-episodes", "0", "--threads", "1", "--workers", "1", "--out", str(tmp_path / "mw")],
                         env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
    card = json.loads((tmp_path / "mw" / "training.json").read_text())
    assert card["workstation"] == "metaworld" and card["tasks"] == ["reach"] and card["steps"] == 4
    (dagger,) = card["dagger"]["rounds"]  # the policy drove an episode on Meta-World and the expert labelled it
    assert dagger["policy"] == "vanilla" and dagger["new_frames"] > 0 and dagger["frames"] == card["frames"] + dagger["new_frames"]
    assert "dagger" not in json.loads((tmp_path / "mw-round0" / "training.json").read_text())  # the base, kept
    bundle = load_bundle(tmp_path / "mw")
    assert bundle.spec.cameras == ("corner2",) and bundle.spec.state_dim == 4 and bundle.spec.image_size == 56
    st = MetaWorldConfig(task="reach", image_size=56).make()
    obs = st.reset(1)
    st.close()
    out = DensePolicy(bundle, seed=0).infer(Observation(obs["images"], obs["state"], obs["task"]))
    assert out["actions"].shape == (bundle.cfg.chunk_size, 4) and np.isfinite(out["actions"]).all()
    bad = subprocess.run([sys.executable, str(script), "--workstation", "metaworld", "--image-size", "100"], env=env,
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "--image-size 100: π0.5's SigLIP needs a multiple of its patch, 14" in bad.stderr
    # without --out it replaced the synthetic workstation's shipped policy; X-VLA ships no Meta-World one to replace
    bad = subprocess.run([sys.executable, str(script), "--workstation", "metaworld", "--family", "xvla"], env=env,
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "X-VLA ships no metaworld policy to replace: pass --out DIR" in bad.stderr


def test_the_shipped_metaworld_checkpoint_is_one_mt10_policy_that_loads_and_acts():
    """runtime/assets/embedded_metaworld: the tiny π0.5 trained on all ten MT10 tasks by examples/train_embedded.py
    (its training card says how), a checkpoint directory `--model` takes as it is."""
    from pathlib import Path

    from builders.metaworld_station import MT10
    from runtime.observation import Observation
    from runtime.policy import DensePolicy, load_bundle

    ckpt = Path(__file__).resolve().parents[2] / "runtime" / "assets" / "embedded_metaworld"
    card = json.loads((ckpt / "training.json").read_text())
    assert card["workstation"] == "metaworld" and card["tasks"] == list(MT10) and card["steps"] == 12000
    assert sum((ckpt / f).stat().st_size for f in ("model.safetensors",)) < 20 << 20
    bundle = load_bundle(str(ckpt), dtype="float32")
    assert bundle.spec.cameras == ("corner2",) and bundle.spec.state_dim == 4 and bundle.spec.image_size == 84
    st = MetaWorldConfig(task="door-open", image_size=84).make()
    obs = st.reset(3)
    st.close()
    out = DensePolicy(bundle, seed=0).infer(Observation(obs["images"], obs["state"], obs["task"]))
    assert out["actions"].shape == (bundle.cfg.chunk_size, 4) and np.isfinite(out["actions"]).all()
    # `--model embedded-metaworld` names it from anywhere, and the evaluation on Meta-World runs it by default
    from runtime.family import family_named, family_of_embedded
    from runtime.sources import check_model, location

    named = load_bundle("embedded-metaworld", dtype="float32")
    assert named.source == "embedded-metaworld" and named.fingerprint() == bundle.fingerprint()
    assert check_model("embedded-metaworld").name == "pi05" and location("embedded-metaworld") == "embedded-metaworld"
    pi05 = family_of_embedded("embedded-metaworld")
    assert pi05.embedded_for("metaworld") == "embedded-metaworld" and pi05.embedded_for("synthetic") == "embedded"
    with pytest.raises(BadInputError, match="ships no X-VLA policy trained on metaworld"):
        family_named("xvla").embedded_for("metaworld")


def test_profile_sweeps_on_metaworld_with_the_policy_that_recorded_the_dataset(tmp_path):
    """`rmuscle profile --sweep` on a Meta-World dataset: ratios from its calls, the sweep's episodes on Meta-World
    with embedded-metaworld (the dataset's recorder), the success-latency plot."""
    runner = CliRunner()
    ds, out, plots = tmp_path / "ds", tmp_path / "profile.json", tmp_path / "plots"
    r = runner.invoke(app, ["record", "--workstation", "metaworld", "--task", "drawer-close", "--out", str(ds),
                            "--policy", "embedded-metaworld", "--episodes-per-region", "1", "--dtype", "float32",
                            "--json"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["profile", str(ds), "--sweep", "--sweep-episodes", "1", "--fidelity-calls", "2",
                            "--max-calls", "12", "--out", str(out), "--plots", str(plots), "--dtype", "float32",
                            "--json"])
    assert r.exit_code == 0, r.output
    prof = json.loads(out.read_text())
    assert prof["workstation"] == "metaworld" and prof["task"] == "drawer-close-v3"
    assert prof["model_source"] == "embedded-metaworld" and 0 < prof["rho_p"] <= 1 and 0 < prof["rho_n"] <= 1
    sweep = prof["sweep"]["methods"]
    assert {"vanilla", "rmuscle_default", "rmuscle_fast", "rmuscle_no_repo"} <= set(sweep)
    assert all(m["episodes"] == 1 for m in sweep.values())
    assert (plots / "success_latency.png").is_file()
    # build-pack and serve take the dataset's recorder without --model: serve ran `embedded` and refused the pack
    from builders.serving import ServeOptions, assemble
    from runtime.server import ServerConfig

    pack, other, ckpt = tmp_path / "pack", tmp_path / "other", tmp_path / "ckpt"
    assert runner.invoke(app, ["build-pack", str(ds), "--out", str(pack), "--dtype", "float32"]).exit_code == 0
    serving = assemble(ServeOptions(packs=[str(pack)], dtype="float32", verify="none"), ServerConfig(port=0))
    try:
        assert serving.bundle.source == "embedded-metaworld"
    finally:
        serving.close()
    r = runner.invoke(app, ["new-checkpoint", "--out", str(ckpt), "--cameras", "corner2", "--state-dim", "4",
                            "--image-size", "84", "--stats-from", str(ds)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["build-pack", str(ds), "--model", str(ckpt), "--out", str(other), "--dtype", "float32"])
    assert r.exit_code == 0, r.output
    with pytest.raises(BadInputError, match="the packs were built by different models .*embedded-metaworld.*pass --model"):
        assemble(ServeOptions(packs=[str(pack), str(other)], dtype="float32"), ServerConfig(port=0))
