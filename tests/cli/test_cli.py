"""The CLI frame: help, version, exit codes, --json, lazy imports (in-process and as a subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys

from typer.testing import CliRunner

from rmuscle_cli.main import app
from runtime import __version__

runner = CliRunner()


def test_help_lists_commands():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0 and "demo" in r.output


def test_version():
    r = runner.invoke(app, ["--version"])
    assert r.exit_code == 0 and r.output.strip() == f"rmuscle {__version__}"


def test_unknown_option_is_exit_2():
    r = runner.invoke(app, ["demo", "--no-such-flag"])
    assert r.exit_code == 2


def test_typed_error_is_one_line_and_exit_2():
    r = runner.invoke(app, ["demo", "--calls", "0"])
    assert r.exit_code == 2
    assert r.stderr.strip() == "rmuscle: error: --calls must be at least 1, got 0"


def test_bad_checkpoint_is_exit_2_naming_the_path(tmp_path):
    r = runner.invoke(app, ["demo", "--model", str(tmp_path)])
    assert r.exit_code == 2
    assert f"{tmp_path}/config.json is missing" in r.stderr and "Traceback" not in r.stderr


def test_demo_json_is_exactly_one_object():
    r = runner.invoke(app, ["demo", "--calls", "2", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["calls"] == 2 and out["config"] == "tiny"
    assert len(out["action_chunk"]) == 10 and len(out["action_chunk"][0]) == 14
    assert {"prefill_ms", "denoise_ms", "infer_ms"} <= set(out["timing_ms"])


def test_subprocess_help_does_not_import_torch_and_exit_codes():
    code = ("import sys; from rmuscle_cli.main import app\n"
            "try:\n    app(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
            "print('torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip().splitlines()[-1] == "False", r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "rmuscle_cli.main", "demo", "--calls", "-1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip() == "rmuscle: error: --calls must be at least 1, got -1"
    r = subprocess.run([sys.executable, "-m", "rmuscle_cli.main", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and __version__ in r.stdout
