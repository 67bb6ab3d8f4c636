"""The corruption matrix: damaged packs × (inspect, validate, serve).

Each fault is applied to a copy of one small pack, the way a buggy writer, a flipped bit or a lost
object would leave it. Every command must answer in one line (refused: exit 2; a check failed:
exit 1) or, for `inspect`, which reads attributes only, show it; none may give a traceback, and
`serve` must never produce a hit from a damaged pack."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rmuscle_cli.main import app
from runtime.errors import RMuscleError
from tests.conftest import expert_pack

runner = CliRunner()


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    from builders.episodes import load_calls
    from runtime.observation import Observation

    root = tmp_path_factory.mktemp("faults")
    pack = expert_pack(root, episodes_per_region=1)
    calls = [Observation(c.images, c.state, c.task) for c in load_calls(root / "eps").calls[:6]]
    return Path(pack.url), calls


def _attrs(pack: Path, **changes) -> None:
    meta = json.loads((pack / "zarr.json").read_text())
    for key, value in changes.items():
        if value is _DELETE:
            meta["attributes"].pop(key, None)
        else:
            meta["attributes"][key] = value
    (pack / "zarr.json").write_text(json.dumps(meta))


def _sizes(pack: Path, **changes) -> None:
    sizes = json.loads((pack / "zarr.json").read_text())["attributes"]["sizes"]
    _attrs(pack, sizes={**sizes, **changes})


def _rewrite(pack: Path, name: str, fn) -> None:
    """New contents for one array with its manifest entry recomputed: integrity passes, values do not."""
    import zarr

    from runtime.pack import content_hash

    group = zarr.open_group(str(pack), mode="r+")
    data = np.asarray(fn(group[name][...]), dtype=group[name].dtype)
    group[name][...] = data
    manifest = group.attrs["manifest"]
    manifest[name]["sha256"] = content_hash(data)
    group.attrs.update({"manifest": manifest})


def _chunk_files(pack: Path, name: str) -> list[Path]:
    return sorted(p for p in (pack / name / "c").rglob("*") if p.is_file())


def _delete_chunk(pack: Path, name: str) -> None:
    _chunk_files(pack, name)[0].unlink()


def _flip_byte(pack: Path, name: str) -> None:
    f = _chunk_files(pack, name)[0]
    b = bytearray(f.read_bytes())
    b[len(b) // 2] ^= 0xFF
    f.write_bytes(bytes(b))


_DELETE = object()
FAULTS = {
    "num_entries 'many'": lambda p: _attrs(p, num_entries="many"),
    "num_entries -1": lambda p: _attrs(p, num_entries=-1),
    "num_entries 0": lambda p: _attrs(p, num_entries=0),
    "num_entries one too many": lambda p: _attrs(p, num_entries=json.loads((p / "zarr.json").read_text())["attributes"]["num_entries"] + 1),
    "sizes missing": lambda p: _attrs(p, sizes=_DELETE),
    "sizes.mask_k 'x'": lambda p: _sizes(p, mask_k="x"),
    "sizes.groups disagrees": lambda p: _sizes(p, groups=7),
    "rho_n 'half'": lambda p: _attrs(p, rho_n="half"),
    "rho_n 1.5": lambda p: _attrs(p, rho_n=1.5),
    "rho_p 0": lambda p: _attrs(p, rho_p=0),
    "instructions 5": lambda p: _attrs(p, instructions=5),
    "instructions []": lambda p: _attrs(p, instructions=[]),
    "task 7": lambda p: _attrs(p, task=7),
    "model_config garbage": lambda p: _attrs(p, model_config="abc"),
    "model_config empty": lambda p: _attrs(p, model_config={}),
    "manifest missing": lambda p: _attrs(p, manifest=_DELETE),
    "manifest sha256 'zz'": lambda p: _attrs(p, manifest={k: {**v, "sha256": "zz"} for k, v in json.loads(
        (p / "zarr.json").read_text())["attributes"]["manifest"].items()}),
    "groups 'x'": lambda p: _attrs(p, groups="x"),
    "groups name step 99": lambda p: _attrs(p, groups=[[0, 99], [5, 6]]),
    "cameras []": lambda p: _attrs(p, cameras=[]),
    "format_version 99": lambda p: _attrs(p, format_version=99),
    "format removed": lambda p: _attrs(p, format=_DELETE),
    "fallback_cosine 'hi'": lambda p: _attrs(p, retrieval={"fallback_cosine": "hi"}),
    "regions ['a']": lambda p: _attrs(p, regions=["a"]),
    "root metadata not JSON": lambda p: (p / "zarr.json").write_text("{not json"),
    "an array's metadata removed": lambda p: (p / "entries" / "step" / "zarr.json").unlink(),
    "masks chunk deleted": lambda p: _delete_chunk(p, "masks/indices"),
    "state chunk deleted": lambda p: _delete_chunk(p, "entries/state"),
    "tokens chunk deleted": lambda p: _delete_chunk(p, "entries/tokens"),
    "episode chunk deleted": lambda p: _delete_chunk(p, "entries/episode"),
    "features shard byte flipped": lambda p: _flip_byte(p, "entries/features"),
    "masks shard byte flipped": lambda p: _flip_byte(p, "masks/indices"),
    "history byte flipped": lambda p: _flip_byte(p, "entries/history"),
    "episode ids 2^31-1": lambda p: _rewrite(p, "entries/episode", lambda a: np.full_like(a, 2**31 - 1)),
    "negative steps": lambda p: _rewrite(p, "entries/step", lambda a: a - 1000),
    "mask indices out of range": lambda p: _rewrite(p, "masks/indices", lambda a: a + 10_000),
    "NaN features": lambda p: _rewrite(p, "entries/features", lambda a: np.full_like(a, np.nan)),
    "one inf feature value": lambda p: _rewrite(p, "entries/features", lambda a: _set_last(a, np.inf)),
    "NaN states": lambda p: _rewrite(p, "entries/state", lambda a: np.full_like(a, np.nan)),
    "tokens outside the vocabulary": lambda p: _rewrite(p, "entries/tokens", lambda a: a + 10**6),
    "no initial entry": lambda p: _rewrite(p, "entries/initial", lambda a: np.zeros_like(a)),
    # issue 32: the pack claims a wider expert and its later steps' masks index past the model's neurons; every
    # check on the pack's own attributes passed, and a gather job then killed the serving thread
    "model_config wider than the model, masks past its neurons": lambda p: _wider_config(p),
    "an array's zarr.json a symlink to another file": lambda p: _symlink_meta(p),
    "an array's zarr.json not JSON": lambda p: (p / "entries" / "step" / "zarr.json").write_text("{not json"),
    "fallback_cosine -1": lambda p: _attrs(p, retrieval={**_root(p)["retrieval"], "fallback_cosine": -1}),
    "initial all true": lambda p: _rewrite(p, "entries/initial", lambda a: np.ones_like(a)),
    "a mask naming one neuron twice": lambda p: _rewrite(p, "masks/indices", _repeat_first),
    "one entry's noise_seed changed": lambda p: _rewrite(p, "entries/noise_seed", lambda a: _set_last(a, a[-1] + 7)),
    "histories in another entry order": lambda p: _rewrite(p, "entries/history", lambda a: a[::-1]),
}


def _root(pack: Path) -> dict:
    return json.loads((pack / "zarr.json").read_text())["attributes"]


def _symlink_meta(pack: Path) -> None:
    meta = pack / "entries" / "step" / "zarr.json"
    meta.unlink()
    meta.symlink_to(pack / "entries" / "episode" / "zarr.json")


def _repeat_first(a: np.ndarray) -> np.ndarray:
    a = a.copy()
    a[..., 1] = a[..., 0]
    return a


def _wider_config(pack: Path) -> None:
    cfg = json.loads((pack / "zarr.json").read_text())["attributes"]["model_config"]
    width = cfg["expert"]["mlp_dim"]
    _attrs(pack, model_config={**cfg, "expert": {**cfg["expert"], "mlp_dim": 2 * width}})

    def past(a):
        a = a.copy()
        a[:, :, 1:] = width  # [entries, layers, groups, k]: the second group's masks (steps >= 5)
        return a

    _rewrite(pack, "masks/indices", past)


def _set_last(a: np.ndarray, value) -> np.ndarray:
    a = a.copy()
    a.reshape(-1)[-1] = value
    return a


def _serve(url: str, calls) -> str:
    """What `serve --pack` does with it (its library path, in-process): refused, or the calls' outcome."""
    from runtime.deploy import CachedPolicy, DeployConfig, Engine
    from runtime.pack import check_fingerprint, open_pack
    from runtime.policy import embedded_bundle

    bundle = embedded_bundle()
    try:
        pack = open_pack(url)
        check_fingerprint(pack, bundle.fingerprint())
        engine = Engine(bundle, DeployConfig(), [pack])
    except RMuscleError as exc:
        assert "\n" not in str(exc)
        return "refused"
    policy = CachedPolicy(bundle, engine=engine)
    policy.warm()
    hits = 0
    for i, obs in enumerate(calls):
        hits += policy.infer(obs, episode_start=i == 0)["rmuscle"]["hit"]
        policy.settle()
    policy.close()
    return "SERVED HITS" if hits else "dense"


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_damaged_pack_is_answered_in_one_line_and_never_served(source, tmp_path, fault):
    pack, calls = source
    bad = tmp_path / "bad.zarr"
    shutil.copytree(pack, bad)
    FAULTS[fault](bad)
    outcome = {}
    for command in ("inspect", "validate"):
        r = runner.invoke(app, [command, str(bad), "--json"])
        assert r.exception is None or isinstance(r.exception, SystemExit), (command, repr(r.exception))
        assert "Traceback" not in r.output, command
        if r.exit_code == 2:
            assert r.stderr.count("\n") == 1 and str(bad) in r.stderr, (command, r.stderr)  # names the pack
        outcome[command] = r.exit_code
    assert outcome["validate"] in (1, 2), fault  # never passes
    assert outcome["inspect"] in (0, 2)  # inspect reads attributes and small columns: data faults show there
    assert _serve(str(bad), calls) == "refused", fault


def test_the_intact_pack_serves_hits(source):
    pack, calls = source
    assert _serve(str(pack), calls) == "SERVED HITS"
    assert runner.invoke(app, ["validate", str(pack), "--json"]).exit_code in (0, 1)


def test_a_pack_damaged_while_serving_is_taken_out_of_service(source, tmp_path):
    from runtime.deploy import CachedPolicy, DeployConfig, Engine
    from runtime.pack import open_pack
    from runtime.policy import embedded_bundle

    pack, calls = source
    live = tmp_path / "live.zarr"
    shutil.copytree(pack, live)
    bundle = embedded_bundle()
    engine = Engine(bundle, DeployConfig(), [open_pack(live)])
    policy = CachedPolicy(bundle, engine=engine)
    policy.warm()  # the initial entries, read while the pack was intact
    shard = _chunk_files(live, "masks/indices")[0]
    b = bytearray(shard.read_bytes())
    b[-1] ^= 0xFF  # the shard index's checksum: no entry's masks can be read any more
    shard.write_bytes(bytes(b))
    reports = []
    for i, obs in enumerate(calls):
        reports.append(policy.infer(obs, episode_start=i == 0)["rmuscle"])
        policy.settle()
    out = [k for k, r in enumerate(reports) if (r["fallback"] or "").startswith("pack bottle_to_pad@v1 out of service")]
    assert out, [r["fallback"] for r in reports]
    assert not any(r["hit"] for r in reports[out[0]:])  # from then on every call runs dense, saying why
    assert "cannot be read" in engine.out_of_service[str(live)]
    (state,) = engine.health()["stores"].values()
    assert state["in_service"] is False and state["ready"] == 0
    policy.close()


def test_a_damaged_pack_never_stops_inspect_of_the_healthy_one_beside_it(source, tmp_path):
    pack, _ = source
    shutil.copytree(pack, tmp_path / "good.zarr")
    shutil.copytree(pack, tmp_path / "bad.zarr")
    _symlink_meta(tmp_path / "bad.zarr")
    r = runner.invoke(app, ["inspect", str(tmp_path / "good.zarr"), "--json"])
    assert r.exit_code == 0, r.output
    assert [v["pack"] for v in json.loads(r.stdout)["versions"]] == ["good.zarr"]
    r = runner.invoke(app, ["inspect", str(tmp_path / "bad.zarr")])
    assert r.exit_code == 2 and "entries/step/zarr.json is a symbolic link" in r.stderr
