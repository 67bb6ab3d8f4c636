"""`rmuscle cluster`: recovers planted structure, reports, plots, and fills thin clusters."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from builders.cluster import cluster_features
from builders.episodes import load_calls
from builders.record import RecordSettings, record
from rmuscle_cli.main import app
from runtime.errors import BadInputError

runner = CliRunner()


def test_recovers_a_planted_mixture():
    from sklearn.metrics import adjusted_rand_score

    rng = np.random.default_rng(0)
    centres = rng.normal(0, 6, (4, 50))
    truth = rng.integers(0, 4, 200)
    x = centres[truth] + rng.normal(0, 1.0, (200, 50))
    labels, k, scores = cluster_features(x, seed=0)
    assert k == 4 and max(scores, key=scores.get) == 4
    assert adjusted_rand_score(truth, labels) >= 0.9


def test_bad_k_and_too_few_calls():
    with pytest.raises(BadInputError, match=r"--k must be in 2..9 for 10 calls, got 12"):
        cluster_features(np.random.default_rng(0).normal(size=(10, 4)), k=12)
    with pytest.raises(BadInputError, match=r"at least 3 policy calls"):
        cluster_features(np.zeros((2, 4)))


@pytest.fixture
def skewed(tmp_path):
    """Regions 0-2 with 2 episodes each, region 3 with one: region 3's cluster is thin."""
    out = tmp_path / "skewed"
    base = dict(task="bottle_to_pad", image_size=56, cameras=("cam_high", "cam_wrist"))
    record(out, RecordSettings(episodes_per_region=2, regions=3, **base))
    record(out, RecordSettings(episodes_per_region=1, region_list=[3], seed=9, **base), append=True)
    return out


def test_cli_report_plot_and_fill(skewed, tmp_path):
    report_path, plot_path = tmp_path / "report.json", tmp_path / "clusters.png"
    args = ["cluster", str(skewed), "--features", "image", "--k", "4", "--min-size", "10"]
    r = runner.invoke(app, [*args, "--out", str(report_path), "--plot", str(plot_path), "--json"])
    assert r.exit_code == 0, r.output
    before = json.loads(r.stdout)
    assert json.loads(report_path.read_text()) == before
    assert sum(c["size"] for c in before["clusters"]) == before["calls"] == len(load_calls(skewed).calls)
    thin = [c for c in before["clusters"] if c["under_represented"]]
    assert thin and before["smallest"] < 10
    assert all(sum(c["regions"].values()) == c["size"] for c in before["clusters"])

    from PIL import Image

    img = np.asarray(Image.open(plot_path).convert("RGB"))
    assert img.shape[0] > 200 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20  # a real picture

    r = runner.invoke(app, [*args, "--fill", "--json"])
    assert r.exit_code == 0, r.output
    after = json.loads(r.stdout)
    assert after["smallest"] >= 10 and after["under_represented"] == []
    majority = sorted({int(max(c["regions"], key=c["regions"].get)) for c in thin})
    assert after["fill"][0]["regions"] == majority and after["calls"] > before["calls"]


def test_model_features_are_the_default(skewed):
    r = runner.invoke(app, ["cluster", str(skewed), "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["features"] == "model" and 2 <= out["k"] <= 8
