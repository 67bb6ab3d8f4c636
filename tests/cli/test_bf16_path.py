"""The README's path and the user's-robot path in bfloat16, on both families, on every machine (bf16 is
emulated where the CPU has no native bf16): a machine with native bf16 runs these by default
(`--dtype auto`), and the suite pins auto to float32, so without this file CI would never see them."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rmuscle_cli.main import app
from tests.runtime.test_recorder import _free_port, _wait_healthz

ROOT = Path(__file__).resolve().parents[2]
BF16 = ["--dtype", "bfloat16"]
runner = CliRunner()


def _json(args: list[str]) -> dict:
    r = runner.invoke(app, [*args, "--json"])
    assert r.exit_code == 0, (args, r.output)
    return json.loads(r.stdout)


def _said_bf16(d: dict) -> None:
    """Each command that ran the model says its precision and why, in --json as on stderr."""
    assert d["dtype"] == "bfloat16" and d["dtype_reason"], d.get("dtype")


def _serve(args: list[str], cwd: Path):
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "rmuscle_cli.main", "serve", *args, "--port", str(port)], cwd=cwd,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    _wait_healthz(port, proc)
    return proc, port


def _stop(proc) -> str:
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    return err


def test_the_readme_path_runs_in_bfloat16(tmp_path, monkeypatch):
    """record → cluster → profile → build-pack --profile → inspect → validate → serve, each with --dtype bfloat16;
    an openpi-protocol client gets finite actions from the bf16 server. X-VLA's path runs in bfloat16 in
    tests/cli/test_readme_path.py."""
    monkeypatch.chdir(tmp_path)
    model, policy = [], "embedded"
    rec = _json(["record", "--task", "bottle_to_pad", "--out", "ep_model", "--episodes-per-region", "1", "--regions", "2",
                 "--policy", policy, "--seed", "0", *BF16])
    _said_bf16(rec)
    assert rec["recorded"] == 2
    os.rename("ep_model", "ep")
    _said_bf16(_json(["cluster", "ep", "--out", "cluster.json", "--plot", "cluster.png", *model, *BF16]))
    prof = _json(["profile", "ep", "--out", "profile.json", "--plots", "plots", "--fidelity-calls", "2", "--sweep",
                  "--sweep-episodes", "1", *model, *BF16])
    _said_bf16(prof)
    assert 0 < prof["rho_p"] <= 1 and 0 < prof["rho_n"] <= 1
    assert {"vanilla", "dp_cache", "nirvana", "rmuscle_default"} <= set(prof["sweep"])  # every method ran in bf16
    built = _json(["build-pack", "ep", "--out", "pack", "--profile", "profile.json", *model, *BF16])
    _said_bf16(built)
    shown = _json(["inspect", "pack"])
    assert shown["precision"] == "bfloat16"
    r = runner.invoke(app, ["validate", "pack", "--json", *(model or ["--model", "embedded"]), *BF16])
    report = json.loads(r.stdout)
    _said_bf16(report)
    assert r.exit_code in (0, 1) and {c["name"] for c in report["checks"]} >= {"integrity", "compatibility", "fidelity"}
    assert all(c["ok"] for c in report["checks"] if c["name"] in ("integrity", "compatibility", "fidelity")), report
    assert "model precision: bfloat16 (asked for" in r.stderr or "model precision: bfloat16 (asked for" in r.output

    from runtime.client import WebsocketPolicy
    from runtime.observation import fake_observation
    from runtime.policy import load_bundle

    proc, port = _serve(["--pack", "pack", *model, *BF16], tmp_path)
    try:
        client = WebsocketPolicy(f"ws://127.0.0.1:{port}")
        assert client.metadata["dtype"] == "bfloat16"
        spec = load_bundle(policy).spec
        reply = client.infer(fake_observation(spec, np.random.default_rng(0)))
        assert np.isfinite(reply["actions"]).all() and reply["actions"].dtype == np.float32
        client.close()
    finally:
        err = _stop(proc)
    assert "bfloat16" in err


def test_the_users_robot_path_runs_in_bfloat16(tmp_path, client_python):
    """serve --dense --record (bf16) with an unmodified openpi-client → build-pack from the recording (bf16) →
    serve --pack-dir --learn (bf16) answering from the pack."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc, port = _serve(["--dense", "--record", str(tmp_path / "served"), *BF16], tmp_path)
    try:
        r = subprocess.run([str(client_python), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1", str(port),
                            "bottle_to_pad", "30", "--episodes", "2", "--report"],
                           capture_output=True, text=True, timeout=600, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        acks = json.loads(r.stdout.strip().splitlines()[-1])["acks"]
        assert [a["recorded"] for a in acks] == [True, True]
    finally:
        _stop(proc)
    built = _json(["build-pack", str(tmp_path / "served"), "--out", str(tmp_path / "packs" / "bottle_to_pad.zarr"),
                   "--preset", "default", *BF16])
    _said_bf16(built)
    assert built["entries"] > 0
    proc, port = _serve(["--pack-dir", str(tmp_path / "packs"), "--learn", "--record", str(tmp_path / "more"), *BF16],
                        tmp_path)
    try:
        r = subprocess.run([str(client_python), str(ROOT / "examples" / "openpi_robot_client.py"), "127.0.0.1", str(port),
                            "bottle_to_pad", "30", "--episodes", "1", "--report"],
                           capture_output=True, text=True, timeout=600, env=env)
        assert r.returncode == 0, r.stderr[-2000:]
        ep = json.loads(r.stdout.strip().splitlines()[-1])["episodes"][0]
        assert any(ep["hits"])  # the bf16-built pack answers the bf16 server
    finally:
        _stop(proc)


@pytest.mark.parametrize("built, served", [("float32", "bfloat16"), ("bfloat16", "float32")])
def test_a_pack_built_in_one_precision_serves_in_the_other(tmp_path, built, served):
    """Same fingerprint whatever --dtype; the pack serves hits in the other precision, with actions as near the
    dense call in that precision as a pack built in it gives."""
    from builders.build_pack import build_pack
    from builders.episodes import load_calls
    from builders.record import RecordSettings, record
    from runtime.deploy import CachedPolicy, DeployConfig
    from runtime.observation import Observation
    from runtime.pack import open_pack
    from runtime.policy import DensePolicy, load_bundle
    from runtime.ratios import PRESETS

    record(tmp_path / "eps", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=2, n_action_steps=5))
    packs = {}
    for dtype in ("float32", "bfloat16"):
        b = load_bundle("embedded", dtype=dtype)
        build_pack(tmp_path / "eps", str(tmp_path / f"{dtype}.zarr"), b)
        packs[dtype] = open_pack(tmp_path / f"{dtype}.zarr")
    assert packs["float32"].model_fingerprint == packs["bfloat16"].model_fingerprint
    assert packs[built].precision == built
    bundle = load_bundle("embedded", dtype=served)
    c = load_calls(tmp_path / "eps").calls[0]  # an episode start, as the pack has it
    obs = Observation(c.images, c.state, c.task)
    dense = DensePolicy(bundle, seed=0).infer(obs, episode_start=True)["actions"]
    gaps = {}
    for dtype in (built, served):
        policy = CachedPolicy(bundle, [packs[dtype]], DeployConfig(PRESETS["default"], t_avl_ms=1e9, calibrate="off"),
                              seed=0)  # calibration timings would turn a cache off on a busy machine
        policy.warm()
        out = policy.infer(obs, episode_start=True)
        policy.close()
        assert out["rmuscle"]["hit"] and np.isfinite(out["actions"]).all()
        gaps[dtype] = float(np.abs(out["actions"] - dense).max())
    scale = float(np.abs(dense).max())
    assert gaps[served] < 0.05 * scale and gaps[built] <= 1.5 * gaps[served] + 1e-3, gaps
