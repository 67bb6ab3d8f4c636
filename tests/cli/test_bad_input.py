"""Bad command lines are answered in one line on stderr, exit 2, before any compute: the cases an
adversarial run of 62 command lines found giving tracebacks."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from builders.record import RecordSettings, record
from rmuscle_cli.main import app

runner = CliRunner()


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad")
    record(d / "ep", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=1, n_action_steps=5))
    (d / "abc.json").write_text(json.dumps({"rho_p": "abc", "rho_n": 0.5}))
    (d / "null.json").write_text(json.dumps({"rho_p": None, "rho_n": 0.5}))
    (d / "list.json").write_text("[1, 2]")
    (d / "adir").mkdir()
    return d


CASES = [
    (["build-pack", "{d}/ep", "--out", "{d}/x.zarr", "--profile", "{d}/abc.json"], "does not match its schema"),
    (["build-pack", "{d}/ep", "--out", "{d}/x.zarr", "--profile", "{d}/null.json"], "does not match its schema"),
    (["build-pack", "{d}/ep", "--out", "{d}/x.zarr", "--profile", "{d}/list.json"], "is not a `rmuscle profile` output"),
    (["build-pack", "{d}/ep", "--out", "{d}/x.zarr", "--profile", "{d}/adir"], "cannot read profile file"),
    (["build-pack", "{d}/ep", "--out", "/proc/x"], "cannot write the pack /proc/x"),
    (["build-pack", "{d}/ep", "--out", ""], "--out is empty"),
    (["build-pack", "{d}/ep", "--out", "{d}/ep"], "exists and is a LeRobot dataset"),
    (["serve", "--dense", "--port", "-1"], "--port"),
    (["serve", "--dense", "--port", "70000"], "--port"),
    (["validate", "{d}/x.zarr", "--fidelity-calls", "0"], "--fidelity-calls"),
    (["validate", "{d}/x.zarr", "--fidelity-calls", "-1"], "--fidelity-calls"),
    (["profile", "{d}/ep", "--max-calls", "0"], "--max-calls"),
    (["profile", "{d}/ep", "--max-calls", "-5"], "--max-calls"),
    (["profile", "{d}/ep", "--out", "/proc/x/profile.json"], "cannot write the profile"),
    (["profile", "{d}/ep", "--plots", "/proc/x/plots"], "cannot write the plots directory"),
    (["cluster", "{d}/ep", "--out", "/proc/x/c.json"], "cannot write the report"),
    # issue 32: numbers without a range, tracebacks, and typer's usage box
    (["serve", "--dense", "--fallback-cosine", "nan"], "--fallback-cosine: nan is not a finite number"),
    (["serve", "--dense", "--fallback-cosine", "1.5"], "--fallback-cosine: 1.5 is outside [-1, 1]"),
    (["validate", "{d}/x.zarr", "--fallback-cosine", "-inf"], "--fallback-cosine"),
    (["serve", "--dense", "--max-frame-mb", "-1"], "--max-frame-mb: -1.0 is outside (0, 4096]"),
    (["serve", "--dense", "--max-frame-mb", "0"], "--max-frame-mb"),
    (["serve", "--dense", "--rho-p", "0"], "--rho-p"),
    (["record", "--task", "bottle_to_pad", "--out", "{d}/r", "--episodes-per-region", "999999999999"],
     "--episodes-per-region: 999999999999 is outside [1, 10000]"),
    (["profile", "{d}/ep", "--coverage-p", "nan"], "--coverage-p"),
    (["serve", "--pack", "{d}/x.zarr", "--preset", "turbo"], "'turbo' is not one of 'fast', 'default', 'slow'"),
    (["record", "--task", "bottle_to_pad", "--out", "{d}/r", "--dtype", "float8"], "'float8' is not one of"),
    (["build-pack"], "Missing argument"),
    (["label", "{d}/ep", "--episodes", "0", "--success", "--failure"], "--success and --failure exclude each other"),
    (["demo", "--out", "/proc/demo"], "cannot write the report folder /proc/demo"),
]


@pytest.mark.parametrize("args,message", CASES, ids=[" ".join(a[:1] + a[2:]) for a, _ in CASES])
def test_bad_command_line_is_one_line_exit_2(ws, args, message):
    r = runner.invoke(app, [a.format(d=ws) for a in args])
    assert r.exit_code == 2, (r.exit_code, r.output[-500:], repr(r.exception))
    assert message in r.output and "Traceback" not in r.output
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith("model precision: ")]
    assert len(lines) == 1 and lines[0].startswith("rmuscle: error: "), r.stderr  # one line, no usage box
