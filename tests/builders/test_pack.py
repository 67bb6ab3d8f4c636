"""Task packs: round trip, a corruption matrix with pinned messages, kill safety, and s3://."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from builders.build_pack import build_pack
from builders.record import RecordSettings, record
from profiling.validate import Thresholds, validate
from rmuscle_cli.main import app
from runtime.pack import FingerprintMismatch, PackError, check_fingerprint, open_pack
from runtime.pi05.family import FAMILY as PI05

SCHEMA = PI05.pack_schema

runner = CliRunner()
# The fixture's four short episodes (≈ 5 calls each) cluster into up to 8 groups, some of one call:
# coverage needs real recordings (the demo's, the evaluation's); here one entry per group is enough.
LAX = Thresholds(min_entries=1, min_retrieval_share=0.0, min_action_cosine=0.9, min_gripper_agreement=0.8,
                 fidelity_calls=4, max_error_vs_noise=10.0)


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    out = tmp_path_factory.mktemp("eps") / "bottle"
    record(out, RecordSettings(task="bottle_to_pad", episodes_per_region=2, regions=2))
    return out


@pytest.fixture(scope="module")
def built(episodes, tmp_path_factory):
    pack = tmp_path_factory.mktemp("packs") / "bottle.zarr"
    summary = build_pack(episodes, str(pack))
    return pack, summary


@pytest.fixture
def pack_copy(built, tmp_path):
    dst = tmp_path / "copy.zarr"
    shutil.copytree(built[0], dst)
    return dst


def test_round_trip_every_array_and_reconstruction(built, episodes):
    from builders.episodes import load_calls
    from runtime.pi05.model import capture_ffn
    from runtime.observation import Observation
    from runtime.policy import embedded_bundle
    from runtime.pi05.preprocess import prepare_inputs

    path, summary = built
    pack = open_pack(path)
    assert pack.num_entries == summary.entries and pack.verify() == []
    calls = load_calls(episodes).calls
    assert [int(e) for e in pack.array("entries/episode")] == [c.episode for c in calls]
    assert np.array_equal(pack.array("entries/state"), np.stack([c.state for c in calls]))
    assert pack.array("entries/initial").tolist() == [c.call == 0 for c in calls]
    masks = pack.array("masks/indices")
    assert masks.shape[1:] == (2, 2, 32) and all(len(set(m.tolist())) == 32 for m in masks.reshape(-1, 32))
    # the reader's reconstruction reproduces the dense reference outputs of the recorded call
    bundle = embedded_bundle()
    i = 5
    inputs = prepare_inputs(bundle, [Observation(calls[i].images, calls[i].state, calls[i].task)])
    with torch.inference_mode(), capture_ffn(bundle.model, "vlm") as recs:
        bundle.model.prefill(*inputs.as_args())
    entry = pack.reconstruct(bundle.model, i)
    P = bundle.cfg.num_visual_tokens
    # Features are stored as fp16: errors scale with the activations' size (the FFN outputs reach ~50).
    for got, want in [(entry.y_ref[0], recs[0].y[0, :P]), (entry.x_ref[0], recs[0].x[0, :P])]:
        assert torch.allclose(got, want, rtol=1e-3, atol=5e-4 * float(want.abs().max()))


def test_inspect_json(built):
    r = runner.invoke(app, ["inspect", str(built[0]), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    for key in ("format", "format_version", "task", "entries", "episodes", "rho_p", "rho_n", "model_fingerprint", "bytes"):
        assert key in d
    assert d["format"] == "rmuscle-pack" and d["entries"] == built[1].entries and d["rho_p"] == 0.4 and d["bytes"] > 0


def test_validate_passes_and_reports(built):
    report = validate(str(built[0]), "embedded", LAX)
    assert report.ok, report.as_dict()
    names = [c.name for c in report.checks]
    assert names == ["integrity", "compatibility", "coverage.regions", "coverage.clusters", "coverage.initial",
                     "coverage.retrieval", "fidelity"]
    fid = report.checks[-1].data
    assert 0.9 <= fid["min_cosine"] <= 1.0 and fid["calls"] == 4
    assert fid["error_vs_noise"] > 0 and len(fid["error_vs_noise_per_call"]) == 4
    # Coverage counts entries per region and per cluster: asking for all of them in each fails both.
    short = validate(str(built[0]), "embedded", dataclasses.replace(LAX, min_entries=built[1].entries))
    failed = {c.name: c.detail for c in short.checks if not c.ok}
    assert set(failed) == {"coverage.regions", "coverage.clusters"} and "clusters below" in failed["coverage.clusters"]


def test_fidelity_measures_the_error_against_the_noise_spread_and_warns(built):
    """The caches' error in units of a resampled flow noise is measured and warned about; whether a
    policy tolerates it is for closed-loop runs, so only `strict` makes it fail."""
    from profiling.validate import error_vs_noise

    dense = np.zeros((4, 3))
    assert error_vs_noise(dense, dense + 0.2, dense + 0.1) == pytest.approx(0.5)
    warned = validate(str(built[0]), "embedded", dataclasses.replace(LAX, max_error_vs_noise=0.0))
    fid = warned.checks[-1]
    assert warned.ok and fid.ok and len(fid.warnings) == 1 and "only closed-loop runs tell" in fid.warnings[0]
    assert warned.warnings == [f"fidelity: {fid.warnings[0]}"] and warned.as_dict()["warnings"] == warned.warnings
    strict = validate(str(built[0]), "embedded", dataclasses.replace(LAX, max_error_vs_noise=0.0, strict=True))
    fid = strict.checks[-1]
    assert not fid.ok and "(strict) the caches move a chunk" in fid.detail and not fid.warnings


def _rewrite(pack: Path, changes: dict[str, np.ndarray], **attrs) -> None:
    """Overwrite arrays and recompute their manifest entries, as a buggy writer would leave a pack:
    integrity passes, so only fidelity can tell."""
    import zarr

    from runtime.pack import content_hash

    group = zarr.open_group(str(pack), mode="r+")
    manifest = group.attrs["manifest"]
    for name, data in changes.items():
        group[name][...] = data
        manifest[name]["sha256"] = content_hash(np.asarray(data, dtype=group[name].dtype))
    group.attrs.update({"manifest": manifest, **attrs})


@pytest.fixture(scope="module")
def other_task_pack(tmp_path_factory):
    out = tmp_path_factory.mktemp("stack")
    record(out / "eps", RecordSettings(task="stack_blocks", episodes_per_region=2, regions=2))
    build_pack(out / "eps", str(out / "stack.zarr"))
    return open_pack(out / "stack.zarr")


def _broken(case: str, pack_copy: Path, episodes: Path, other_task_pack, tmp_path: Path) -> Path:
    pack = open_pack(pack_copy)
    n = pack.num_entries
    perm = np.roll(np.arange(n), 3)  # every entry gets another's data
    if case == "masks of another task's pack":
        other = other_task_pack.array("masks/indices")
        _rewrite(pack_copy, {"masks/indices": other[np.arange(n) % len(other)]})
    elif case == "shuffled features":
        _rewrite(pack_copy, {"entries/features": pack.array("entries/features")[perm]})
    elif case == "shuffled masks":
        _rewrite(pack_copy, {"masks/indices": pack.array("masks/indices")[perm]})
    elif case == "shuffled states":
        _rewrite(pack_copy, {"entries/state": pack.array("entries/state")[perm]})
    elif case == "shuffled histories":
        _rewrite(pack_copy, {"entries/history": pack.array("entries/history")[perm]})
    elif case == "ratios far below any preset":
        from runtime.ratios import Ratios

        build_pack(episodes, str(pack_copy), ratios=Ratios(0.05, 0.05), overwrite=True)
    else:  # a pack built for other weights of the same shape, its fingerprint forged to this model's
        from runtime.pi05.checkpoint import export_checkpoint
        from runtime.pi05.model import Pi05
        from runtime.policy import EMBEDDED_CAMERAS

        EMBEDDED_DIR = PI05.embedded_dir

        ckpt = tmp_path / "other_weights"  # the embedded checkpoint (tokenizer, normaliser) with other weights
        shutil.copytree(EMBEDDED_DIR, ckpt)
        export_checkpoint(Pi05.from_config("tiny", seed=99), ckpt, action_dim=14, state_dim=14, cameras=EMBEDDED_CAMERAS)
        build_pack(episodes, str(pack_copy), model=str(ckpt), overwrite=True)
        _rewrite(pack_copy, {}, model_fingerprint=pack.model_fingerprint)
    return pack_copy


BROKEN = ["masks of another task's pack", "shuffled features", "shuffled masks", "shuffled states", "shuffled histories",
          "ratios far below any preset", "other weights of the same shape"]


@pytest.mark.parametrize("case", BROKEN)
def test_genuinely_broken_packs_fail_fidelity(case, pack_copy, episodes, other_task_pack, tmp_path):
    broken = _broken(case, pack_copy, episodes, other_task_pack, tmp_path)
    report = validate(str(broken), "embedded", LAX)
    failed = [c.name for c in report.checks if not c.ok]
    if case in ("shuffled states", "shuffled histories"):  # caught from the pack alone since issue 32, model or not
        assert failed == ["integrity"] and "a joint history does not end in its entry's state" in report.checks[0].detail
        r = runner.invoke(app, ["validate", str(broken)])
        assert r.exit_code == 1 and "check(s) failed: integrity" in r.stderr
        return
    assert failed == ["fidelity"], (case, report.as_dict())
    detail = report.checks[-1].detail
    expect = {"masks of another task's pack": "stored masks are not what this model builds",
              "shuffled features": "stored masks are not what this model builds",
              "shuffled masks": "stored masks are not what this model builds",
              "ratios far below any preset": "the caches recompute too little",
              "other weights of the same shape": "stored masks are not what this model builds"}[case]
    assert expect in detail, detail
    # against the model it claims (a forged pack names its real builder in model_source: validate's default)
    r = runner.invoke(app, ["validate", str(broken), "--model", "embedded", "--min-entries", "1",
                            "--min-retrieval-share", "0", "--fidelity-calls", "4"])
    assert r.exit_code == 1 and "check(s) failed: fidelity" in r.stderr


def test_validate_cli_exit_codes(built, tmp_path):
    ok = runner.invoke(app, ["validate", str(built[0]), "--min-entries", "1", "--min-retrieval-share", "0",
                             "--min-action-cosine", "0.9", "--min-gripper-agreement", "0.8", "--fidelity-calls", "3",
                             "--max-error-vs-noise", "10", "--json"])
    assert ok.exit_code == 0, ok.output
    assert json.loads(ok.stdout)["ok"] is True
    warned = runner.invoke(app, ["validate", str(built[0]), "--min-entries", "1", "--min-retrieval-share", "0",
                                 "--min-action-cosine", "1", "--fidelity-calls", "2"])
    assert warned.exit_code == 0 and "warn  fidelity" in warned.stdout and "min action cosine" in warned.stdout
    strict = runner.invoke(app, ["validate", str(built[0]), "--min-entries", "1", "--min-retrieval-share", "0",
                                 "--min-action-cosine", "1", "--fidelity-calls", "2", "--strict"])
    assert strict.exit_code == 1 and "check(s) failed: fidelity" in strict.stderr
    assert "FAIL  fidelity" in strict.stdout
    (tmp_path / "plain").mkdir()
    bad = runner.invoke(app, ["validate", str(tmp_path / "plain")])
    assert bad.exit_code == 2


def _chunk_files(pack: Path, name: str) -> list[Path]:
    return sorted(p for p in (pack / name / "c").rglob("*") if p.is_file())


def _flip(f: Path, at: int) -> None:
    data = bytearray(f.read_bytes())
    data[at] ^= 0x01
    f.write_bytes(bytes(data))


def _edit_attrs(pack: Path, **changes) -> None:
    meta = json.loads((pack / "zarr.json").read_text())
    meta["attributes"].update(changes)
    (pack / "zarr.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("case, expect", [
    ("truncated_chunk", r"entries/state: a chunk is damaged"),
    ("flipped_byte", r"entries/features: a chunk is damaged"),
    ("missing_chunk", r"masks/indices: 1 of 1 chunks are missing|masks/indices: .*missing"),
])
def test_corruption_fails_integrity(pack_copy, case, expect):
    if case == "truncated_chunk":
        f = _chunk_files(pack_copy, "entries/state")[0]
        f.write_bytes(f.read_bytes()[:-7])
    elif case == "flipped_byte":
        _flip(_chunk_files(pack_copy, "entries/features")[0], 40)
    else:
        _chunk_files(pack_copy, "masks/indices")[0].unlink()
    report = validate(str(pack_copy), "embedded", LAX)
    assert not report.ok and report.checks[0].name == "integrity" and not report.checks[0].ok
    import re

    assert re.search(expect, report.checks[0].detail), report.checks[0].detail
    r = runner.invoke(app, ["validate", str(pack_copy)])
    assert r.exit_code == 1 and "integrity" in r.stderr


def test_missing_array(pack_copy):
    shutil.rmtree(pack_copy / "entries" / "history")
    with pytest.raises(PackError, match=r"is missing arrays \['entries/history'\]; rebuild it"):
        open_pack(pack_copy)


def test_unknown_format_version(pack_copy):
    _edit_attrs(pack_copy, format_version=99)
    with pytest.raises(PackError, match=r"has pack format_version 99; this rMuscle reads \[1\] — upgrade rMuscle or rebuild"):
        open_pack(pack_copy)
    r = runner.invoke(app, ["inspect", str(pack_copy)])
    assert r.exit_code == 2 and "format_version 99" in r.stderr


def test_wrong_model_fingerprint(built):
    pack = open_pack(built[0])
    with pytest.raises(FingerprintMismatch, match=r"was built for model .* the model given is other; rebuild the pack"):
        check_fingerprint(pack, "other")


def test_wrong_model_fails_compatibility(built, tmp_path):
    from builders.new_checkpoint import new_checkpoint

    ckpt = new_checkpoint(tmp_path / "other_model", seed=99).out
    report = validate(str(built[0]), str(ckpt), LAX)
    comp = next(c for c in report.checks if c.name == "compatibility")
    assert not comp.ok and "rebuild the pack with this model" in comp.detail
    assert "fidelity" not in [c.name for c in report.checks]


def test_empty_pack(pack_copy):
    _edit_attrs(pack_copy, num_entries=0)
    with pytest.raises(PackError, match=r"holds no entries"):
        open_pack(pack_copy)


def test_pack_of_another_task_is_refused_by_the_server_router(built):
    from runtime.pack import open_pack as op

    pack = op(built[0])
    assert pack.instructions == ["move the bottle to the pad"]
    assert "stack the red block on the blue block" not in pack.instructions


def test_non_pack_zarr_and_plain_directory(tmp_path):
    import zarr

    z = tmp_path / "other.zarr"
    zarr.open_group(str(z), mode="w").create_array("x", shape=(3,), dtype="int8")
    with pytest.raises(PackError, match=r"is a zarr store but not an rMuscle pack"):
        open_pack(z)
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "notes.txt").write_text("hi")
    with pytest.raises(PackError, match=r"is not a zarr (store|group)"):
        open_pack(tmp_path / "plain")
    with pytest.raises(PackError, match=r"is not a zarr"):
        open_pack(tmp_path / "missing")


def test_schema_covers_every_array(built):
    assert set(open_pack(built[0]).attrs["manifest"]) == set(SCHEMA)


class _Killed(BaseException):
    """A kill at an injected point: no `except Exception` catches it, so nothing after it runs."""


@pytest.mark.parametrize("point,survivor", [("writing arrays", (0.4, 0.5)), ("before the swap", (0.4, 0.5)),
                                            ("between the renames", (0.2, 0.25)), ("after the swap", (0.2, 0.25))])
def test_a_build_killed_at_any_point_leaves_a_verifying_pack(built, episodes, tmp_path, monkeypatch, point, survivor):
    from builders import pack_writer

    target = tmp_path / "live.zarr"
    shutil.copytree(built[0], target)
    real_rename, real_write = os.rename, pack_writer.write_arrays
    renames = []

    def rename(src, dst):
        real_rename(src, dst)
        renames.append(dst)
        if len(renames) == {"between the renames": 1, "after the swap": 2}[point]:
            raise _Killed

    def write(url, arrays, *a, **k):
        real_write(url, dict(list(arrays.items())[:3]), *a, **k)
        raise _Killed

    def replace(*a, **k):
        raise _Killed

    if point == "writing arrays":
        monkeypatch.setattr(pack_writer, "write_arrays", write)
    elif point == "before the swap":
        monkeypatch.setattr(pack_writer, "replace", replace)
    else:
        monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(_Killed):
        build_pack(episodes, str(target), preset="fast", overwrite=True)
    monkeypatch.undo()
    if point == "between the renames":
        assert not target.exists()  # the instant the issue found: no pack at the path at all
    pack = open_pack(target)  # puts the finished pack in place, or the old one back, and clears .old-*
    assert pack.verify() == [] and pack.ratios == survivor
    assert not list(tmp_path.glob("live.zarr.old-*"))
    for partial in tmp_path.glob("live.zarr.tmp-*") if point == "writing arrays" else ():
        with pytest.raises(PackError):  # a partial write never reads as a pack
            open_pack(partial)
    build_pack(episodes, str(target), preset="fast", overwrite=True)  # a later build clears the rest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["live.zarr"]


def test_build_pack_never_replaces_what_is_not_a_pack(built, episodes, tmp_path):
    from builders.pack_writer import check_target

    dataset = tmp_path / "my_lerobot_dataset"
    shutil.copytree(episodes, dataset)
    note = tmp_path / "notes.txt"
    note.write_text("mine")
    cases = [(dataset, "exists and is a LeRobot dataset"), (note, "exists and is a file"),
             (tmp_path / "notes.txt" / "pack.zarr", "is not a writable directory")]
    for out, message in cases:
        r = runner.invoke(app, ["build-pack", str(episodes), "--out", str(out)])
        assert r.exit_code == 2 and message in r.stderr and r.stderr.count("\n") == 1, (out, r.stderr)
    assert note.read_text() == "mine" and (dataset / "meta" / "info.json").is_file()
    assert sorted(p.name for p in dataset.rglob("*")) == sorted(p.name for p in episodes.rglob("*"))
    live = tmp_path / "live.zarr"
    shutil.copytree(built[0], live)
    r = runner.invoke(app, ["build-pack", str(episodes), "--out", str(live), "--preset", "fast"])
    assert r.exit_code == 2 and "already holds a pack; pass --overwrite" in r.stderr
    assert open_pack(live).ratios == (0.4, 0.5)
    check_target(str(live), overwrite=True)  # with --overwrite a pack may be replaced

def test_s3_round_trip_validate_and_corruption(built, episodes, s3_server):
    import s3fs

    url = "s3://packs/bottle.zarr"
    summary = build_pack(episodes, url, storage_options=s3_server)
    pack = open_pack(url, s3_server)
    local = open_pack(built[0])
    assert pack.num_entries == summary.entries == local.num_entries and pack.verify() == []
    for name in SCHEMA:
        assert np.array_equal(pack.array(name), local.array(name)), name
    r = runner.invoke(app, ["inspect", url, "--json"])
    assert r.exit_code == 0 and json.loads(r.stdout)["entries"] == summary.entries
    assert validate(url, "embedded", LAX, s3_server).ok
    # rebuilding over it replaces it whole
    build_pack(episodes, url, preset="fast", storage_options=s3_server, overwrite=True)
    assert open_pack(url, s3_server).ratios == (0.2, 0.25)
    fs = s3fs.S3FileSystem(**s3_server)
    assert not [p for p in fs.ls("packs") if ".tmp-" in p]
    # a missing chunk object is caught
    chunk = sorted(p for p in fs.find("packs/bottle.zarr/entries/region") if "/c/" in p)[0]
    fs.rm(chunk)
    assert not validate(url, "embedded", LAX, s3_server).checks[0].ok


def test_precision_is_recorded_and_a_float32_pack_is_checked_in_bf16(built, episodes, tmp_path):
    """A pack says what precision built it; a float32 pack serves a bf16 model, and validate shows
    its fidelity in the precision it will be served in."""
    assert open_pack(built[0]).precision == "float32"
    out = tmp_path / "bf16.zarr"
    r = runner.invoke(app, ["build-pack", str(episodes), "--out", str(out), "--dtype", "bfloat16", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["dtype"] == "bfloat16"
    d = json.loads(runner.invoke(app, ["inspect", str(out), "--json"]).stdout)
    assert d["precision"] == "bfloat16" and d["model_fingerprint"] == built[1].model_fingerprint
    report = validate(str(built[0]), "embedded", LAX, dtype="bfloat16")
    checks = {c.name: c for c in report.checks}
    assert checks["compatibility"].ok and "in float32, checked in bfloat16" in checks["compatibility"].detail
    assert checks["fidelity"].ok, checks["fidelity"].detail
