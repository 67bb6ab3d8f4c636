"""`rmuscle profile`: exact curves on planted structure, the profile schema, plots, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from profiling import coverage as cov
from profiling.profile import PROFILE_SCHEMA, validate_profile
from rmuscle_cli.main import app
from runtime.errors import BadInputError

runner = CliRunner()


def test_token_coverage_exact_on_planted_rows():
    # 10 rows; rows 0-1 carry 80 % of the output change; drift ranks row 2 first, then 0, then 1.
    out_change = np.array([4.0, 4.0, 1.0, 0.5, 0.5, 0, 0, 0, 0, 0])
    drift = np.array([0.9, 0.8, 1.0, 0.1, 0.2, 0, 0, 0, 0, 0])
    c = cov.token_coverage(drift, out_change, fractions=[0.1, 0.2, 0.3, 0.5, 1.0])
    assert np.allclose(c["input_ranked"], [0.1, 0.5, 0.9, 1.0, 1.0])
    assert np.allclose(c["optimal"], [0.4, 0.8, 0.9, 1.0, 1.0])
    assert np.allclose(c["random"], [0.1, 0.2, 0.3, 0.5, 1.0])


def test_planted_structure_orders_the_curves_at_every_fraction():
    rng = np.random.default_rng(0)
    for _ in range(20):
        change = rng.gamma(0.5, 1.0, 200)  # a few rows carry most of the change
        drift = change + rng.normal(0, 0.3 * change.std(), 200)  # drift predicts it, noisily
        c = cov.token_coverage(drift, change)
        assert np.all(c["optimal"] >= c["input_ranked"] - 1e-12)
        assert np.all(c["input_ranked"] >= c["random"] - 1e-12)


def test_coverage_never_exceeds_one_in_float32():
    # A float32 running sum ended an ulp above the total on the DAgger policy's demo: profile.json
    # then failed its own schema (maximum 1.0000001) and `rmuscle demo` exited 2.
    # Whether an input overshoots depends on how numpy sums on this CPU: use the first seed that does here.
    def overshoot(seed):
        x = np.random.default_rng(seed).random(32, dtype=np.float32) ** 4
        return x if (np.cumsum(np.sort(x)[::-1]) / x.sum()).max() > 1 else None

    x = next((x for x in map(overshoot, range(1000)) if x is not None), None)
    assert x is not None, "no float32 input overshoots its total on this machine"
    c = cov.token_coverage(x, x)
    assert max(c["input_ranked"].max(), c["optimal"].max()) <= 1.0 and c["optimal"][-1] == 1.0
    assert cov.neuron_coverage(x[None]).max() <= 1.0


def test_neuron_coverage_exact():
    c = np.array([[8.0, 1.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    assert np.allclose(cov.neuron_coverage(c, fractions=[0.25, 0.5, 1.0]), [[0.8, 0.9, 1.0], [0.25, 0.5, 1.0]])


def test_overlap_and_group_mask_coverage_exact():
    a = np.array([5, 4, 3, 0, 0, 0.0])
    b = np.array([5, 0, 3, 4, 0, 0.0])
    assert cov.overlap(a, b, 3) == pytest.approx(2 / 3)
    ref = np.array([[5, 4, 0, 0], [5, 4, 0, 0], [0, 0, 5, 4], [0, 0, 5, 4]], float)
    g = cov.group_mask_coverage(ref, ref, 2)
    assert np.allclose(g["step_specific"], 1.0) and np.allclose(g["two_groups"], 1.0)
    assert np.allclose(g["one_shared"], 0.5)  # one mask of 2 holds one neuron of each half


def test_ratio_choice_is_the_smallest_meeting_the_target():
    f = [0.1, 0.2, 0.3, 0.4]
    assert cov.smallest_meeting(f, [0.5, 0.79, 0.81, 0.9], 0.8) == 0.3
    assert cov.smallest_meeting(f, [0.1, 0.2, 0.3, 0.4], 0.8) == 1.0


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    from builders.record import RecordSettings, record

    d = tmp_path_factory.mktemp("prof")
    record(d / "bottle", RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=3, n_action_steps=10))
    record(d / "stack", RecordSettings(task="stack_blocks", episodes_per_region=1, regions=2, n_action_steps=10))
    return d


def test_profile_cli_writes_a_valid_profile_and_plots(datasets, tmp_path):
    out, plots = tmp_path / "profile.json", tmp_path / "plots"
    r = runner.invoke(app, ["profile", str(datasets / "bottle"), "--out", str(out), "--plots", str(plots),
                            "--compare", str(datasets / "stack"), "--json", "--max-calls", "30"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    assert {"rho_p", "rho_n", "coverage_at_chosen", "coverage_at_default"} <= set(summary)
    prof = json.loads(out.read_text())
    validate_profile(prof)
    import jsonschema

    jsonschema.validate(prof, PROFILE_SCHEMA)
    assert prof["coverage_at_chosen"]["p"] >= 0.8 - 1e-9 and prof["coverage_at_chosen"]["n"] >= 0.84 - 1e-9
    assert prof["overlap"]["different_task"] is not None
    fid = prof["fidelity"]  # the chosen ratios and each preset, against the policy's own noise spread
    assert [r["name"] for r in fid["ratios"]] == ["chosen", "fast", "default", "slow"]
    assert (fid["ratios"][0]["rho_p"], fid["ratios"][0]["rho_n"]) == (prof["rho_p"], prof["rho_n"])
    for r in fid["ratios"]:  # what decides passes at every preset; the error figure only warns
        assert r["ok"] and 0 < r["token_coverage"] <= 1 and 0 < r["neuron_coverage"] <= 1, r
        assert r["error_vs_noise"] > 0 and bool(r["warnings"]) == (r["error_vs_noise"] > fid["max_error_vs_noise"])
    assert prof["choice"] == {"rho_p": prof["rho_p"], "rho_n": prof["rho_n"], "by": "coverage targets", "ok": True,
                              "coverage_choice": {"rho_p": prof["rho_p"], "rho_n": prof["rho_n"]}, "reason": None}
    assert summary["fidelity"] == fid
    from PIL import Image

    for name in ("token_coverage", "neuron_coverage", "overlap", "group_masks"):
        img = np.asarray(Image.open(prof["plots"][name]).convert("RGB"))
        assert img.shape[0] > 200 and img.shape[1] > 300 and len(np.unique(img.reshape(-1, 3), axis=0)) > 30, name
    # build-pack consumes it
    from builders.build_pack import build_pack
    from runtime.pack import open_pack

    build_pack(datasets / "bottle", str(tmp_path / "p.zarr"), profile=out)
    assert open_pack(tmp_path / "p.zarr").ratios == (prof["rho_p"], prof["rho_n"])


def test_targets_below_what_validate_accepts_give_the_nearest_passing_ratios(datasets, tmp_path):
    """Coverage targets so low that the chosen ratios recompute too little: profile says so, writes the
    nearest candidate that passes validate's fidelity check, and the pack built from it validates."""
    from builders.build_pack import build_pack
    from profiling.validate import Thresholds, validate

    out = tmp_path / "profile.json"
    r = runner.invoke(app, ["profile", str(datasets / "bottle"), "--out", str(out), "--coverage-p", "0.05",
                            "--coverage-n", "0.05", "--max-calls", "30"])
    assert r.exit_code == 0, r.output
    prof = json.loads(out.read_text())
    choice = prof["choice"]
    assert choice["coverage_choice"] == {"rho_p": 0.05, "rho_n": 0.05} and choice["ok"]
    assert choice["by"] == "nearest passing candidate (fast)" and (prof["rho_p"], prof["rho_n"]) == (0.2, 0.25)
    assert "the caches recompute too little" in choice["reason"]
    assert "fail validate's fidelity check" in " ".join(r.output.split()) and "nearest passing candidate" in r.output
    build_pack(datasets / "bottle", str(tmp_path / "p.zarr"), profile=out)
    report = validate(str(tmp_path / "p.zarr"), "embedded", Thresholds(min_entries=1, min_retrieval_share=0.0))
    assert next(c for c in report.checks if c.name == "fidelity").ok


def test_profile_schema_rejects_a_broken_file():
    with pytest.raises(BadInputError, match="does not match its schema"):
        validate_profile({"format": "rmuscle-profile"})


def test_profile_bad_input(datasets, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    r = runner.invoke(app, ["profile", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "not a LeRobotDataset" in r.stderr
    # another model's episodes: a checkpoint with other cameras
    from builders.new_checkpoint import new_checkpoint

    ckpt = new_checkpoint(tmp_path / "ckpt", cameras=("cam0", "cam1"), seed=1).out
    r = runner.invoke(app, ["profile", str(datasets / "bottle"), "--model", str(ckpt)])
    assert r.exit_code == 2 and "lacks the checkpoint's cameras ['cam0', 'cam1']" in r.stderr and "--camera-map" in r.stderr
    # an empty dataset (no policy calls)
    empty = tmp_path / "empty"
    ds = LeRobotDataset.create("x/y", fps=10, root=empty, use_videos=False,
                               features={"observation.state": {"dtype": "float32", "shape": (2,), "names": None}})
    ds.finalize()
    r = runner.invoke(app, ["profile", str(empty)])
    assert r.exit_code == 2
    r = runner.invoke(app, ["profile", str(datasets / "bottle"), "--coverage-p", "1.5"])
    assert r.exit_code == 2 and "--coverage-p: 1.5 is outside (0, 1]" in r.stderr
    r = runner.invoke(app, ["profile", str(datasets / "bottle"), "--compare", str(datasets / "bottle")])
    assert r.exit_code == 2 and "holds the same task" in r.stderr
