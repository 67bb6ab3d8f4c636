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
