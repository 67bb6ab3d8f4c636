"""Policy calls out of datasets rMuscle did not write: LeRobot's own API, video cameras at native
size and other names, outcomes chosen or read from a column, and one-line refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from builders.episodes import load_calls
from builders.preflight import CallSource, parse_episode_list
from rmuscle_cli.main import app
from runtime.errors import BadInputError
from runtime.policy import embedded_bundle
from tests.conftest import lerobot_dataset

runner = CliRunner()
MAP = {"top": "cam_high", "wrist": "cam_wrist"}


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return lerobot_dataset(tmp_path_factory.mktemp("plain") / "ds", episodes=4)


def test_a_plain_lerobot_dataset_gives_calls_every_n_action_steps(plain):
    bundle = embedded_bundle()
    calls = load_calls(plain, spec=bundle.spec, source=CallSource(camera_map=MAP), call_every=bundle.call_every)
    assert calls.meta["tool"] == "lerobot" and calls.cameras == ("cam_high", "cam_wrist")
    frames = {c.episode: [] for c in calls.calls}
    for c in calls.calls:
        frames[c.episode].append(c.frame)
    assert sorted(frames) == [0, 1, 2, 3] and all(f == list(range(0, 10 * len(f), 10)) for f in frames.values())
    assert [c.call for c in calls.calls if c.episode == 0] == list(range(len(frames[0])))
    assert all(c.images["cam_high"].shape == (48, 64, 3) and c.images["cam_high"].dtype == np.uint8 for c in calls.calls)
    assert any("policy calls every 10 frames" in n for n in calls.notes)
    assert any("references: all 4 episodes" in n for n in calls.notes)  # no outcome recorded: all count, said so
    assert any("from clustering the episodes' first frames" in n for n in calls.notes)
    assert {c.region for c in calls.calls} <= {0, 1, 2} and len({c.region for c in calls.calls}) >= 2
    every5 = load_calls(plain, spec=bundle.spec, source=CallSource(call_every=5, camera_map=MAP))
    assert len(every5.calls) > len(calls.calls)


def test_outcomes_choose_the_references(plain, tmp_path):
    bundle = embedded_bundle()
    chosen = load_calls(plain, spec=bundle.spec, source=CallSource(success_episodes=(0, 2), camera_map=MAP))
    assert chosen.episodes() == [0, 2]
    others = load_calls(plain, spec=bundle.spec, source=CallSource(failed_episodes=(1,), camera_map=MAP))
    assert others.episodes() == [0, 2, 3]
    with pytest.raises(BadInputError, match=r"--success-episodes names episode\(s\) \[7\] that .* does not hold"):
        load_calls(plain, spec=bundle.spec, source=CallSource(success_episodes=(7,), camera_map=MAP))
    marked = lerobot_dataset(tmp_path / "marked", episodes=4, video=False, success_column=True)
    calls = load_calls(marked, spec=bundle.spec, source=CallSource(camera_map=MAP))
    assert calls.episodes() == [0, 2] and any("next.success" in n for n in calls.notes)


def test_a_dataset_that_does_not_fit_the_checkpoint_is_refused_in_one_line(plain, tmp_path):
    bundle = embedded_bundle()
    with pytest.raises(BadInputError, match=r"lacks the checkpoint's cameras \['cam_high', 'cam_wrist'\] \(it has "
                                            r"\['top', 'wrist'\]\); pass --camera-map .* --camera-map top=cam_high"):
        load_calls(plain, spec=bundle.spec)
    with pytest.raises(BadInputError, match=r"--camera-map names dataset cameras \['side'\]"):
        load_calls(plain, spec=bundle.spec, source=CallSource(camera_map={"side": "cam_high"}))
    from runtime.observation import ObservationSpec

    with pytest.raises(BadInputError, match=r"has 14-D observation.state, the checkpoint expects 8-D"):
        load_calls(plain, spec=ObservationSpec(("cam_high", "cam_wrist"), 56, 8), source=CallSource(camera_map=MAP))
    for text, option in (("0,x", "--success-episodes"), ("-1", "--failed-episodes")):
        with pytest.raises(BadInputError, match=option):
            parse_episode_list(text, option)
    with pytest.raises(BadInputError, match="exclude each other"):
        CallSource(success_episodes=(0,), failed_episodes=(1,))


def test_build_pack_and_validate_on_a_plain_dataset_from_the_cli(plain, tmp_path):
    pack = tmp_path / "plain.zarr"
    r = runner.invoke(app, ["build-pack", str(plain), "--out", str(pack), "--camera-map", "top=cam_high",
                            "--camera-map", "wrist=cam_wrist", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["task"] == "move_the_bottle_to_the_pad" and d["arm_layout"] == "6+1,6+1" and d["episodes"] == 4
    assert any("the task moves arm(s) [1] only" in n for n in d["notes"])
    r = runner.invoke(app, ["validate", str(pack), "--min-entries", "1", "--min-retrieval-share", "0", "--json"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["cluster", str(plain), "--camera-map", "top=cam_high", "--camera-map", "wrist=cam_wrist",
                            "--min-size", "1000", "--fill"])  # every cluster thin: --fill would record
    assert r.exit_code == 2 and "record more episodes on your robot" in r.stderr  # only the synthetic workstation can


def test_an_episode_without_a_policy_call_is_refused(tmp_path):
    from builders.record import RecordSettings, record

    out = tmp_path / "rec"
    record(out, RecordSettings(task="bottle_to_pad", episodes_per_region=1, regions=2))
    import pyarrow.parquet as pq

    f = next((out / "data").rglob("*.parquet"))
    table = pq.read_table(f)
    col = table.column("rmuscle.call")
    values = col.to_pylist()
    ep = table.column("episode_index").to_numpy()
    for i in np.flatnonzero(ep == 1):  # episode 1 loses every call mark
        values[i] = [-1] if isinstance(values[i], list) else -1
    import pyarrow as pa

    table = table.set_column(table.column_names.index("rmuscle.call"), "rmuscle.call", pa.array(values, type=col.type))
    pq.write_table(table, f)
    with pytest.raises(BadInputError, match=r"episode\(s\) \[1\] hold no policy call"):
        load_calls(out)
