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
    r = runner.invoke(app, ["demo", "--eval-episodes", "0"])
    assert r.exit_code == 2
    assert r.stderr.strip() == ("rmuscle: error: Invalid value for --eval-episodes: 0 is outside [1, 10000] "
                                "(see `rmuscle demo --help`)")


def test_bad_checkpoint_is_exit_2_naming_the_path(tmp_path):
    r = runner.invoke(app, ["inspect", str(tmp_path / "nothing")])
    assert r.exit_code == 2 and "Traceback" not in r.stderr
    r = runner.invoke(app, ["validate", "--model", str(tmp_path), str(tmp_path)])
    assert r.exit_code == 2


def test_shortened_demo_completes_episodes_for_both_methods(tmp_path):
    r = runner.invoke(app, ["demo", "--out", str(tmp_path / "demo"), "--episodes-per-region", "1", "--eval-episodes", "2",
                            "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)  # exactly one JSON object on stdout
    methods = [row["method"] for row in out["table"]]
    assert methods == ["vanilla", "rmuscle_default"]
    for row in out["table"]:
        assert row["episodes"] == 2 and row["avg_calls_all"] >= 1 and (row["avg_calls"] is None or row["avg_calls"] >= 1)
        for key in ("success_rate", "success_ci95", "latency_median_ms", "latency_p90_ms", "speedup", "bench_latency_ms",
                    "bench_speedup"):
            assert key in row
    assert out["table"][1]["hit_rate"] > 0  # rMuscle used its pack
    assert all(out["validation"].values()), out["validation"]  # every check passes; figures may warn
    assert all(w.startswith("fidelity: ") for w in out["validation_warnings"])
    report = tmp_path / "demo"
    for f in ("profile.json", "table.md", "table.json", "clusters.json", "validation.json", "plots/token_coverage.png"):
        assert (report / f).is_file(), f
    assert "| vanilla |" in (report / "table.md").read_text()


def test_subprocess_help_does_not_import_torch_and_exit_codes():
    code = ("import sys; from rmuscle_cli.main import app\n"
            "try:\n    app(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
            "print('torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.stdout.strip().splitlines()[-1] == "False", r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-m", "rmuscle_cli.main", "demo", "--eval-episodes", "-1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().startswith("rmuscle: error: Invalid value for --eval-episodes: -1 is "
                                                             "outside [1, 10000]") and len(r.stderr.strip().splitlines()) == 1
    r = subprocess.run([sys.executable, "-m", "rmuscle_cli.main", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and __version__ in r.stdout


import pytest  # noqa: E402


@pytest.mark.parametrize("command, option", [("record", "--json"), ("cluster", "--json"), ("profile", "--json"),
                                             ("build-pack", "--json"), ("inspect", "--json"), ("validate", "--json"),
                                             ("serve", "--record"), ("label", "--json"), ("demo", "--json")])
def test_every_command_has_help(command, option):
    r = runner.invoke(app, [command, "--help"])
    assert r.exit_code == 0 and option in r.output


@pytest.mark.parametrize("command", ["record", "cluster", "profile", "build-pack", "validate", "serve"])
def test_every_command_that_loads_a_model_takes_config_and_tokenizer(command):
    r = runner.invoke(app, [command, "--help"])
    assert "--config" in r.output and "--tokenizer" in r.output


def test_record_refuses_a_checkpoint_for_another_robot(tmp_path):
    from builders.new_checkpoint import new_checkpoint

    ckpt = new_checkpoint(tmp_path / "franka", state_dim=8, action_dim=7, seed=1).out
    r = runner.invoke(app, ["record", "--task", "bottle_to_pad", "--out", str(tmp_path / "o"), "--policy", str(ckpt)])
    assert r.exit_code == 2 and "takes 8-D states; the synthetic workstation's robot has 7" in r.stderr
    assert "Traceback" not in r.output


@pytest.mark.parametrize("command", ["record", "cluster", "profile", "build-pack", "validate", "serve", "demo"])
def test_every_command_that_runs_a_model_takes_dtype(command):
    r = runner.invoke(app, [command, "--help"])
    assert "--dtype" in r.output and "bfloat16" in r.output


def test_a_bad_dtype_is_exit_2():
    r = runner.invoke(app, ["validate", "x.zarr", "--dtype", "float16"])
    assert r.exit_code == 2


_LIBRARY_LOGS = """
import logging, sys
from rmuscle_cli.output import configure
configure(verbose=sys.argv[1] == "1", quiet=False)
lib = logging.getLogger("somelib")  # prints through its own handler and propagates, as transformers does under CI=1
lib.addHandler(logging.StreamHandler())
lib.warning("own-handler warning")
logging.warning("bare logging.warning")  # would install basicConfig's root handler
logging.getLogger("rmuscle.deploy").warning("rmuscle warning")
logging.getLogger("otherlib").error("library error")
"""


@pytest.mark.parametrize("verbose", [True, False])
def test_other_libraries_log_lines_print_once_and_only_under_verbose(verbose):
    r = subprocess.run([sys.executable, "-c", _LIBRARY_LOGS, "1" if verbose else "0"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert lines.count("own-handler warning") == 1  # its own handler's line; never a second from the root
    assert lines.count("bare logging.warning") == (1 if verbose else 0)
    assert lines.count("rmuscle warning") == 1 and lines.count("library error") == 1
    assert not any(line.startswith("WARNING:") for line in lines)  # basicConfig never ran
