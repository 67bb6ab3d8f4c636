"""Units of work (builders/units.py) here and on a two-node Ray cluster on loopback: the same results,
a worker killed mid-run retried, a stopped run resumed, failures reported by name."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from builders.units import Unit, UnitsFailed, cached, run_units


# -- unit functions (module level: a Ray worker imports them by name) ----------------------------------

def square(cache: dict, x: int, log: str | None = None) -> dict:
    loads = cached(cache, "loads", lambda: {"n": 0})
    loads["n"] += 1
    if log:
        with open(log, "a") as f:
            f.write(f"{x} {os.getpid()}\n")
    return {"x": x, "y": x * x, "worker_units": loads["n"]}


def die_once(cache: dict, x: int, marker: str) -> dict:
    """Kills its worker process the first time it runs (a node lost mid-run), then succeeds."""
    m = Path(marker)
    if not m.exists():
        m.write_text("died")
        os._exit(1)
    return {"x": x}


def always_dies(cache: dict) -> dict:
    os._exit(1)


def threads_of(cache: dict) -> dict:
    import torch

    return {"threads": torch.get_num_threads()}


def held_bundle(cache: dict, model: str, dtype: str) -> dict:
    from builders.units import worker_bundle

    held = next(iter(cache.values()), None)
    return {"same": held is not None and worker_bundle(cache, model, dtype) is held}


def raises(cache: dict) -> dict:
    raise ValueError("a bad input in this unit")


def squares(n: int, log: Path | None = None) -> list[Unit]:
    return [Unit(f"sq-{i}", "tests.builders.test_units:square", {"x": i, "log": str(log) if log else None}, group="g")
            for i in range(n)]


def results_only(rs: dict) -> dict:
    return {k: {"x": v["x"], "y": v["y"]} for k, v in rs.items()}


# -- in this process ----------------------------------------------------------------------------------

def test_units_run_here_in_order_and_write_each_result(tmp_path):
    rs = run_units(squares(4), out=tmp_path)
    assert list(rs) == ["sq-0", "sq-1", "sq-2", "sq-3"]
    assert [r["y"] for r in rs.values()] == [0, 1, 4, 9]
    assert rs["sq-3"]["worker_units"] == 4  # one cache for the run: loaded once
    saved = json.loads((tmp_path / "sq-2.json").read_text())
    assert saved["result"]["y"] == 4 and saved["key"] == squares(4)[2].key(saved["threads"])


def test_a_stopped_run_resumes_with_only_its_unfinished_units(tmp_path):
    log = tmp_path / "calls.log"

    def stop_after_two(p):
        if p.done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_units(squares(5, log), out=tmp_path / "u", on_progress=stop_after_two)
    assert len(log.read_text().splitlines()) == 2
    seen = []
    rs = run_units(squares(5, log), out=tmp_path / "u", resume=True, on_progress=lambda p: seen.append(p.resumed))
    assert [r["y"] for r in rs.values()] == [0, 1, 4, 9, 16]
    assert [int(line.split()[0]) for line in log.read_text().splitlines()] == [0, 1, 2, 3, 4]  # 0, 1 ran once
    assert seen[0] == 2


def test_resume_reruns_a_unit_whose_inputs_changed(tmp_path):
    run_units(squares(2), out=tmp_path)
    changed = [Unit("sq-0", "tests.builders.test_units:square", {"x": 7}), squares(2)[1]]
    rs = run_units(changed, out=tmp_path, resume=True)
    assert rs["sq-0"]["y"] == 49 and rs["sq-1"]["y"] == 1


def test_resume_reruns_units_written_on_other_threads(tmp_path):
    """The threads a unit ran on are one of its inputs: its sums are ordered by them."""
    log = tmp_path / "calls.log"
    run_units(squares(2, log), out=tmp_path / "u", threads=1)
    run_units(squares(2, log), out=tmp_path / "u", resume=True, threads=1)
    assert len(log.read_text().splitlines()) == 2
    run_units(squares(2, log), out=tmp_path / "u", resume=True, threads=2)
    assert len(log.read_text().splitlines()) == 4


def test_units_run_on_the_threads_asked_and_give_this_process_its_own_back():
    import torch

    before = torch.get_num_threads()
    rs = run_units([Unit("t", "tests.builders.test_units:threads_of")], threads=1)
    assert rs["t"]["threads"] == 1 and torch.get_num_threads() == before


def test_without_resume_every_unit_runs_again(tmp_path):
    log = tmp_path / "calls.log"
    run_units(squares(2, log), out=tmp_path / "u")
    run_units(squares(2, log), out=tmp_path / "u")
    assert len(log.read_text().splitlines()) == 4


def test_units_get_absolute_local_paths_and_urls_as_given(tmp_path, monkeypatch):
    """A worker on another node does not run in the driver's working folder."""
    from builders.units import load_args, shared_path

    monkeypatch.chdir(tmp_path)
    (tmp_path / "ckpt").mkdir()
    assert shared_path("packs/a.zarr") == str(tmp_path / "packs" / "a.zarr")
    assert shared_path("s3://bucket/a.zarr") == "s3://bucket/a.zarr"
    args = load_args("ckpt", "float32", tokenizer="tok/tokenizer.model")
    assert args["model"] == str(tmp_path / "ckpt") and args["tokenizer"] == str(tmp_path / "tok" / "tokenizer.model")
    assert load_args("embedded", None)["model"] == "embedded"


def test_a_local_run_reuses_the_model_its_caller_holds():
    import types

    from builders.units import holding

    bundle = types.SimpleNamespace(source="embedded", cfg=types.SimpleNamespace(dtype="float32"), meta={})
    rs = run_units([Unit("b", "tests.builders.test_units:held_bundle", {"model": "embedded", "dtype": "float32"})],
                   cache=holding(bundle))
    assert rs["b"]["same"]


def test_ray_without_the_extra_is_refused_naming_it(monkeypatch):
    import builtins

    from runtime.errors import BadInputError

    real = builtins.__import__
    monkeypatch.setattr(builtins, "__import__",
                        lambda name, *a, **k: (_ for _ in ()).throw(ImportError(name)) if name == "ray" else real(name, *a, **k))
    from builders.units import connect

    with pytest.raises(BadInputError, match=r"pip install 'rmuscle\[ray\]'"):
        connect("auto")


# -- on a two-node Ray cluster (loopback) -------------------------------------------------------------

@pytest.fixture(scope="module")
def cluster():
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    c.add_node(num_cpus=1)
    c.wait_for_nodes()
    from builders.units import connect

    connect(c.address)
    yield c
    ray.shutdown()
    c.shutdown()


def test_two_nodes_give_the_same_results_as_one_process(cluster, tmp_path):
    here = run_units(squares(6), out=tmp_path / "here")
    there = run_units(squares(6), out=tmp_path / "ray", ray=cluster.address, workers=2, threads=1)
    assert results_only(there) == results_only(here)
    assert max(r["worker_units"] for r in there.values()) > 1  # a worker took several units on what it loaded


def test_a_worker_killed_mid_run_has_its_unit_retried(cluster, tmp_path):
    units = squares(3) + [Unit("dies-once", "tests.builders.test_units:die_once",
                               {"x": 5, "marker": str(tmp_path / "died")})]
    retried = []
    rs = run_units(units, out=tmp_path / "u", ray=cluster.address, workers=2, threads=1,
                   on_progress=lambda p: retried.append(p.retried))
    assert (tmp_path / "died").read_text() == "died"  # it did die once
    assert rs["dies-once"] == {"x": 5} and max(retried) == 1
    assert results_only({k: v for k, v in rs.items() if k != "dies-once"}) == results_only(run_units(squares(3)))


def test_units_that_fail_are_reported_by_name_the_rest_written(cluster, tmp_path):
    units = squares(2) + [Unit("bad", "tests.builders.test_units:raises"),
                          Unit("lost", "tests.builders.test_units:always_dies")]
    with pytest.raises(UnitsFailed) as err:
        run_units(units, out=tmp_path, ray=cluster.address, workers=2, retries=1, threads=1)
    assert set(err.value.failed) == {"bad", "lost"}
    assert "ValueError: a bad input in this unit" in err.value.failed["bad"]
    assert "died 2 times" in err.value.failed["lost"]
    assert (tmp_path / "sq-0.json").exists() and (tmp_path / "sq-1.json").exists()


def test_units_on_more_threads_than_a_node_holds_are_refused_naming_the_flag(cluster):
    from runtime.errors import BadInputError

    with pytest.raises(BadInputError, match="largest node has 1 CPU.*--unit-threads 1"):
        run_units(squares(2), ray=cluster.address, threads=2)


def test_an_evaluation_slice_on_two_nodes_matches_the_local_run(cluster, tmp_path):
    """Episodes of two methods over one task's pack: the same success table and pack digest with Ray."""
    from profiling.evaluate import units_quality

    args = (("bottle_to_pad",), 2, ("vanilla", "rmuscle_default"))
    here, here_digest = units_quality(*args, tmp_path / "here", refs_per_region=1, threads=1)
    there, there_digest = units_quality(*args, tmp_path / "ray", refs_per_region=1, ray=cluster.address, workers=2,
                                        threads=1)
    for table in (here, there):
        for m in table["bottle_to_pad"].values():
            m.pop("latency_ms"), m.pop("latency_p90_ms")
    assert there == here and there_digest == here_digest
    assert len(list((tmp_path / "ray" / "units").glob("bottle_to_pad-*.json"))) == 4


# -- several packs from the command line --------------------------------------------------------------

@pytest.fixture(scope="module")
def two_datasets(tmp_path_factory):
    from builders.record import RecordSettings, record

    d = tmp_path_factory.mktemp("two")
    for name, task, seed in (("bottle", "bottle_to_pad", 0), ("stack", "stack_blocks", 1)):
        record(d / name, RecordSettings(task=task, episodes_per_region=1, regions=2, n_action_steps=5, seed=seed))
    return d


def _cli(*args):
    from typer.testing import CliRunner

    from rmuscle_cli.main import app

    return CliRunner().invoke(app, [*map(str, args)])


def test_build_pack_of_two_datasets_names_each_pack_and_resumes(two_datasets, tmp_path):
    d = two_datasets
    r = _cli("build-pack", d / "bottle", d / "stack", "--out", tmp_path / "packs", "--preset", "default",
             "--dtype", "float32", "--json")
    assert r.exit_code == 0, r.output
    packs = json.loads(r.stdout)["packs"]
    assert [Path(p["pack"]).name for p in packs] == ["bottle.zarr", "stack.zarr"]
    from runtime.pack import open_pack

    assert [open_pack(tmp_path / "packs" / f"{n}.zarr").content_digest() for n in ("bottle", "stack")] == \
        [p["content"] for p in packs]
    again = _cli("build-pack", d / "bottle", d / "stack", "--out", tmp_path / "packs", "--preset", "default",
                 "--dtype", "float32", "--resume", "--json")  # both finished: nothing rebuilt, nothing refused
    assert again.exit_code == 0, again.output
    assert [p["content"] for p in json.loads(again.stdout)["packs"]] == [p["content"] for p in packs]
    r = _cli("validate", tmp_path / "packs" / "bottle.zarr", tmp_path / "packs" / "stack.zarr", "--dtype", "float32",
             "--fidelity-calls", "2", "--min-entries", "0", "--json")
    reports = json.loads(r.stdout)
    assert [Path(p["pack"]).name for p in reports["packs"]] == ["bottle.zarr", "stack.zarr"]
    assert r.exit_code == (0 if reports["ok"] else 1)


def test_two_datasets_with_one_folder_name_are_refused(two_datasets, tmp_path):
    import shutil

    (tmp_path / "other").mkdir()
    shutil.copytree(two_datasets / "bottle", tmp_path / "other" / "bottle")
    r = _cli("build-pack", two_datasets / "bottle", tmp_path / "other" / "bottle", "--out", tmp_path / "packs",
             "--preset", "default")
    assert r.exit_code == 2 and "share a folder name (bottle)" in r.stderr


def test_a_two_pack_build_on_two_nodes_has_the_local_builds_hashes(cluster, two_datasets, tmp_path):
    d = two_datasets
    digests = {}
    for where, extra in (("here", []), ("ray", ["--ray", cluster.address, "--workers", "2"])):
        r = _cli("build-pack", d / "bottle", d / "stack", "--out", tmp_path / where, "--preset", "default",
                 "--dtype", "float32", "--unit-threads", "1", "--json", *extra)
        assert r.exit_code == 0, r.output
        digests[where] = [p["content"] for p in json.loads(r.stdout)["packs"]]
    assert digests["ray"] == digests["here"]
    r = _cli("validate", tmp_path / "ray" / "bottle.zarr", tmp_path / "ray" / "stack.zarr", "--dtype", "float32",
             "--fidelity-calls", "2", "--min-entries", "0", "--unit-threads", "1", "--json", "--ray", cluster.address)
    here = _cli("validate", tmp_path / "here" / "bottle.zarr", tmp_path / "here" / "stack.zarr", "--dtype", "float32",
                "--fidelity-calls", "2", "--min-entries", "0", "--unit-threads", "1", "--json")
    strip = lambda out: [[(c["name"], c["ok"]) for c in p["checks"]] for p in json.loads(out)["packs"]]  # noqa: E731
    assert strip(r.stdout) == strip(here.stdout)


def test_a_profile_sweep_on_two_nodes_chooses_what_one_process_chooses(cluster, two_datasets, tmp_path):
    """The fidelity candidates and the sweep's episodes as units: the same ratios, figures and outcomes."""
    from profiling.profile import profile

    runs = {}
    for where, ray in (("here", None), ("ray", cluster.address)):
        prof = profile(two_datasets / "bottle", "embedded", max_calls=20, sweep_episodes=1, fidelity_calls=2,
                       dtype="float32", work=tmp_path / where, ray=ray, workers=2, threads=1)
        runs[where] = ((prof["rho_p"], prof["rho_n"]), prof["fidelity"],
                       {m: r["outcomes"] for m, r in prof["sweep"]["methods"].items()})
    assert runs["ray"] == runs["here"]
    assert len(list((tmp_path / "ray" / "units").glob("sweep-*.json"))) == len(runs["here"][2])
