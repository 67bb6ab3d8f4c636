"""The README's path on the embedded default, verbatim: every step exits 0, and serve serves the
ratios the pack was built with."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from rmuscle_cli.main import app

ROOT = Path(__file__).resolve().parents[2]
README_PATH = """\
rmuscle record --task bottle_to_pad --out ep --episodes-per-region 1 --policy embedded --seed 0
rmuscle cluster ep --out cluster.json --plot cluster.png
rmuscle profile ep --out profile.json --plots plots
rmuscle build-pack ep --out pack --profile profile.json
rmuscle validate pack
rmuscle serve --pack pack
""".splitlines()


def _healthz(port: int) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
            return json.loads(r.read())
    except OSError:
        return None


def test_the_readme_path_exits_0_at_every_step(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    for command in README_PATH[:-1]:
        r = runner.invoke(app, shlex.split(command)[1:])
        assert r.exit_code == 0, (command, r.output)
    assert "FAIL" not in r.stdout and "pass  fidelity" in r.stdout  # validate's report
    prof = json.loads((tmp_path / "profile.json").read_text())
    from runtime.pack import open_pack

    assert prof["model_fingerprint"] == open_pack(str(tmp_path / "pack")).model_fingerprint  # profile → build-pack

    serve = subprocess.Popen([sys.executable, "-m", "rmuscle_cli.main", *shlex.split(README_PATH[-1])[1:]], cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        deadline = time.monotonic() + 120
        while _healthz(8000) is None:
            assert serve.poll() is None, serve.communicate()[1][-2000:]
            assert time.monotonic() < deadline, "serve did not answer /healthz within 120 s"
            time.sleep(0.2)
        from runtime.client import WebsocketPolicy
        from runtime.observation import fake_observation
        from runtime.policy import embedded_bundle

        client = WebsocketPolicy("ws://127.0.0.1:8000")
        served = client.metadata["packs"][0]
        assert served["ratios"] == {"rho_p": prof["rho_p"], "rho_n": prof["rho_n"]} and served["ratios_source"] == "pack"
        obs = fake_observation(embedded_bundle().spec, np.random.default_rng(0))
        reply = client.infer(obs)
        assert reply["actions"].shape == (10, 14) and reply["rmuscle"]["ratios"] == served["ratios"]
        client.close()
    finally:
        serve.send_signal(signal.SIGINT)
        try:
            _, err = serve.communicate(timeout=60)
        finally:
            serve.kill()  # never left holding port 8000 for the next run
    assert serve.returncode == 0, err[-2000:]
    assert f"at ρp={prof['rho_p']} ρn={prof['rho_n']} (pack)" in " ".join(err.split())


XVLA_README_PATH = """\
rmuscle record --task bottle_to_pad --out ep --episodes-per-region 2 --policy embedded-xvla --seed 0 --dtype bfloat16
rmuscle cluster ep --out cluster.json --plot cluster.png --dtype bfloat16
rmuscle profile ep --out profile.json --fidelity-calls 4 --sweep --sweep-episodes 1 --dtype bfloat16
rmuscle build-pack ep --out pack --profile profile.json --dtype bfloat16
rmuscle inspect pack
rmuscle validate pack --dtype bfloat16
rmuscle serve --pack pack --model embedded-xvla --dtype bfloat16
""".splitlines()


def test_the_xvla_readme_path_exits_0_at_every_step_and_names_one_fingerprint(tmp_path, monkeypatch):
    """record → cluster → profile --sweep → build-pack --profile → inspect → validate → serve on the embedded X-VLA,
    in bfloat16 on every machine: the later commands run the model that recorded the dataset (no --model), every
    method of the sweep runs, and the profile, the pack, validate and serve agree on the fingerprint (neither a
    cache wrapper nor the cast changes it)."""
    from tests.cli.test_bf16_path import _serve, _stop

    monkeypatch.chdir(tmp_path)
    runner = CliRunner()
    for command in XVLA_README_PATH[:-1]:
        r = runner.invoke(app, shlex.split(command)[1:])
        assert r.exit_code == 0, (command, r.output)
        if command.startswith(("rmuscle cluster", "rmuscle profile", "rmuscle build-pack")):
            assert "model: embedded-xvla (recorded ep" in r.stderr and "model precision: bfloat16" in r.stderr, r.stderr
    assert "FAIL" not in r.stdout and "pass  compatibility" in r.stdout and "pass  fidelity" in r.stdout
    assert "model: embedded-xvla (built pack" in r.stderr
    prof = json.loads((tmp_path / "profile.json").read_text())
    assert {"vanilla", "dp_cache", "nirvana", "rmuscle_default"} <= set(prof["sweep"]["methods"])
    from runtime.pack import open_pack

    pack = open_pack(str(tmp_path / "pack"))
    assert prof["model_fingerprint"] == pack.model_fingerprint and pack.attrs["model_source"] == "embedded-xvla"

    serve, port = _serve(shlex.split(XVLA_README_PATH[-1])[2:], tmp_path)
    try:
        from runtime.client import WebsocketPolicy
        from runtime.observation import fake_observation
        from runtime.policy import load_bundle

        client = WebsocketPolicy(f"ws://127.0.0.1:{port}")
        assert client.metadata["model_fingerprint"] == pack.model_fingerprint and client.metadata["dtype"] == "bfloat16"
        served = client.metadata["packs"][0]
        assert served["ratios"] == {"rho_p": prof["rho_p"], "rho_n": prof["rho_n"]} and served["in_service"]
        reply = client.infer(fake_observation(load_bundle("embedded-xvla").spec, np.random.default_rng(0)))
        assert reply["actions"].shape == (10, 14) and np.isfinite(reply["actions"]).all()
        client.close()
    finally:
        _stop(serve)
