"""Independent units of work (one episode of one method, one sweep point, one pack) run in this
process or on a Ray cluster, with the same results either way.

A unit is a named call `fn(cache, **args)` of a module-level function, a pure function of its JSON
arguments (seeds, paths, names) whose result is JSON. `cache` is the worker's own dict: what a unit
loads into it (a model, a pack) stays for that worker's next units, so a model loads once per
worker, not once per unit; units of one `group` go to a worker that already holds the group when
one is free. Data moves by path (a local path on one box, `s3://…` on a cluster), never through
Ray's object store in bulk.

Bit for bit needs one more input than the arguments: the threads a unit's matrix products run on (a
GEMM split over two threads sums in another order than over one). Every unit runs on `threads` of them,
here and on each Ray worker (which reserves that many CPUs), so a run's results do not depend on where
its units ran or on how many workers took them.

With `out`, each result is written atomically to `out/NAME.json` as its unit ends, with a key of its
inputs; `resume` keeps those whose key matches and runs only the rest. On Ray a unit whose worker
dies runs again on a fresh worker, at most `retries` more times; a unit that raises is not retried
(it would raise again) and is reported by name with the others that failed.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
from collections import deque
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from runtime.errors import BadInputError, CheckFailedError, RMuscleError
from runtime.jsonio import write_json_atomic

RAY_ADDRESS_ENV = "RMUSCLE_RAY_ADDRESS"
# What the workers need of the driver's environment (Ray starts them from its own).
FORWARDED_ENV = ("RMUSCLE_NATIVE_BF16", "MUJOCO_GL", "PYOPENGL_PLATFORM", "HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE")


@dataclass(frozen=True)
class Unit:
    name: str  # unique in a run, a file name: out/NAME.json
    fn: str  # "module:function", called as fn(cache, **args)
    args: dict = field(default_factory=dict)
    group: str = ""  # units that load the same things (a model and a pack)

    def key(self, threads: int) -> str:
        """What the result is a function of: the function, its arguments and the threads it runs on."""
        return hashlib.sha256(json.dumps({"fn": self.fn, "args": self.args, "threads": threads},
                                         sort_keys=True).encode()).hexdigest()


@dataclass
class Progress:
    total: int
    done: int = 0  # finished here, or kept from a run being resumed
    running: int = 0
    failed: int = 0
    resumed: int = 0
    retried: int = 0
    workers: int = 1


class UnitsFailed(CheckFailedError):
    """Some units failed (raised, or their worker died more often than the retries allow); the others'
    results are written under `out`, so `--resume` redoes only these."""

    def __init__(self, failed: dict[str, str]):
        self.failed = failed
        names = ", ".join(f"{n} ({why})" for n, why in list(failed.items())[:5])
        more = f" and {len(failed) - 5} more" if len(failed) > 5 else ""
        super().__init__(f"{len(failed)} unit(s) failed: {names}{more}; fix the cause and rerun with --resume")


def call(unit: Unit, cache: dict) -> dict:
    """Run one unit in this process."""
    module, _, name = unit.fn.partition(":")
    return getattr(importlib.import_module(module), name)(cache, **unit.args)


def cached(cache: dict, key, make: Callable):
    """`cache[key]`, made once per worker."""
    if key not in cache:
        cache[key] = make()
    return cache[key]


def shared_path(url) -> str:
    """A path as a unit gets it: a local one made absolute (a worker need not run in the driver's working
    folder), a URL as given."""
    url = str(url)
    if "://" in url and not url.startswith("file://"):
        return url
    return str(Path(url.removeprefix("file://")).resolve())


def load_args(model: str, dtype: str | None, config: str | None = None, tokenizer=None,
              lerobot_version: str | None = None) -> dict:
    """`worker_bundle`'s arguments, JSON: a model that is a local folder and the tokenizer as absolute paths,
    a model name ("embedded") as given."""
    return {"model": shared_path(model) if Path(str(model)).exists() else str(model), "dtype": dtype, "config": config,
            "tokenizer": shared_path(tokenizer) if tokenizer else None, "lerobot_version": lerobot_version}


def bundle_args(bundle) -> dict:
    """How a worker loads `bundle` again (`worker_bundle`'s arguments): its source, load options, precision."""
    opts = bundle.meta.get("load_options") or {}
    return load_args(bundle.source, bundle.cfg.dtype, opts.get("config"), opts.get("tokenizer"), opts.get("lerobot_version"))


def _bundle_key(model: str, dtype: str | None = None, config: str | None = None, tokenizer: str | None = None,
                lerobot_version: str | None = None) -> tuple:
    return ("bundle", model, dtype, config, tokenizer, lerobot_version)


def worker_bundle(cache: dict, model: str, dtype: str | None = None, config: str | None = None,
                  tokenizer: str | None = None, lerobot_version: str | None = None):
    """The model a unit runs, loaded once per worker."""
    from runtime.policy import load_bundle

    return cached(cache, _bundle_key(model, dtype, config, tokenizer, lerobot_version),
                  lambda: load_bundle(model, config=config, tokenizer=tokenizer, dtype=dtype,
                                      lerobot_version=lerobot_version))


def holding(bundle) -> dict:
    """A cache for `run_units`' local worker that already holds the caller's `bundle`: units run here reuse it
    instead of loading the model again."""
    return {_bundle_key(**bundle_args(bundle)): bundle}


def default_threads() -> int:
    """The threads a unit runs on unless told: this process's (torch's default, the cores here)."""
    import torch

    return torch.get_num_threads()


@contextmanager
def _threads(n: int):
    """This process's torch threads set to `n` for the units it runs, and given back after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def ray_address(flag: str | None) -> str | None:
    """`--ray`'s value, else RMUSCLE_RAY_ADDRESS, else None (no Ray)."""
    return flag or os.environ.get(RAY_ADDRESS_ENV) or None


def _result_path(out: Path, unit: Unit) -> Path:
    return Path(out) / f"{unit.name}.json"


def kept_result(out: Path | None, unit: Unit, threads: int | None = None) -> dict | None:
    """A result written by an earlier run of the same unit (same inputs, same threads), or None."""
    if out is None:
        return None
    path = _result_path(out, unit)
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    key = unit.key(threads or default_threads())
    return saved["result"] if isinstance(saved, dict) and saved.get("key") == key else None


def run_units(units: Iterable[Unit], out: Path | None = None, ray: str | None = None, resume: bool = False,
              on_progress: Callable[[Progress], None] | None = None, retries: int = 2,
              workers: int | None = None, threads: int | None = None, cache: dict | None = None) -> dict[str, dict]:
    """Every unit's result, by name, in the order given. `ray` None runs them here, one after another (no Ray
    import); "auto" joins the Ray instance `ray start` made or starts a local one over every core; any other
    value is a cluster address. `workers` caps the Ray workers (default: as many as the cluster's CPUs hold
    at `threads` each); `threads` (default `default_threads()`) is what every unit runs on, anywhere. `cache`:
    the local worker's, when a caller runs several runs here (what it loaded stays for the next)."""
    units = list(units)
    threads = threads or default_threads()
    names = [u.name for u in units]
    if len(set(names)) != len(names):
        raise ValueError("unit names must be unique in a run")
    results: dict[str, dict] = {}
    if resume:
        for u in units:
            if (r := kept_result(out, u, threads)) is not None:
                results[u.name] = r
    pending = [u for u in units if u.name not in results]
    progress = Progress(total=len(units), done=len(results), resumed=len(results))
    report = on_progress or (lambda _p: None)
    report(progress)

    def finished(unit: Unit, result: dict) -> None:
        if out is not None:
            write_json_atomic(_result_path(out, unit), {"unit": unit.name, "key": unit.key(threads), "threads": threads,
                                                        "result": result})
        results[unit.name] = result
        progress.done += 1

    if pending:
        if ray is None:
            cache = {} if cache is None else cache
            with _threads(threads):
                for unit in pending:
                    progress.running = 1
                    report(progress)
                    finished(unit, call(unit, cache))
                    progress.running = 0
                    report(progress)
        else:
            failed = _run_on_ray(pending, ray, finished, progress, report, retries, workers, threads)
            if failed:
                raise UnitsFailed(failed)
    return {n: results[n] for n in names}


# -- Ray --------------------------------------------------------------------------------------------

def connect(address: str, num_cpus: int | None = None):
    """Ray, initialised for this process: joined to `address`, or for "auto" to the running instance, else a
    local one over every core (`num_cpus`: over that many, oversubscribed or not). Refuses in one line when
    Ray is not installed."""
    try:
        import ray
    except ImportError:
        raise BadInputError("--ray needs Ray, an optional extra: pip install 'rmuscle[ray]'") from None
    if ray.is_initialized():
        return ray
    env = {"env_vars": {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}}
    opts = {"runtime_env": env, "log_to_driver": False, "configure_logging": False}
    if address == "auto":
        try:
            ray.init(address="auto", **opts)
        except ConnectionError:  # no instance is running: a local one over this machine's cores
            ray.init(include_dashboard=False, num_cpus=num_cpus, **opts)
    else:
        try:
            ray.init(address=address, **opts)
        except (ConnectionError, ValueError) as exc:
            raise BadInputError(f"cannot join the Ray cluster at {address} ({str(exc).splitlines()[0][:120]}); "
                                "check the address `ray start --head` printed, or pass --ray auto") from None
    return ray


class _Worker:
    """One Ray worker process: runs units on `threads` threads, keeping what they load in its cache."""

    def __init__(self, threads: int):
        import torch

        torch.set_num_threads(threads)  # this process is the worker's own
        self.cache: dict = {}

    def run(self, unit: dict) -> dict:
        return call(Unit(**unit), self.cache)


def _one_line(exc: BaseException) -> str:
    cause = getattr(exc, "cause", None) or exc
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[0][:160]}" if text else type(cause).__name__


def _run_on_ray(pending: list[Unit], address: str, finished, progress: Progress, report, retries: int,
                workers: int | None, threads: int) -> dict[str, str]:
    ray = connect(address)
    from ray.exceptions import RayActorError, RayTaskError

    largest = max((int(n["Resources"].get("CPU", 0)) for n in ray.nodes() if n.get("Alive")), default=0)
    if largest < threads:
        raise BadInputError(f"each unit runs on {threads} threads but the Ray cluster's largest node has {largest} CPU(s): "
                            f"pass --unit-threads {max(largest, 1)} (a local run matches it with the same value)")
    remote = ray.remote(num_cpus=threads, max_restarts=0, max_task_retries=0)(_Worker)
    room = max(int(ray.cluster_resources().get("CPU", threads)) // threads, 1)  # workers the cluster holds at once
    n = max(1, min(workers or room, room, len(pending)))
    actors = [remote.remote(threads) for _ in range(n)]
    holds: dict = {a: set() for a in actors}  # actor → groups it has loaded
    idle, queue = list(actors), deque(pending)
    inflight: dict = {}  # object ref → (unit, actor)
    deaths: dict[str, int] = {}
    failed: dict[str, str] = {}
    progress.workers = n

    def take(actor) -> Unit:
        for i, u in enumerate(queue):  # the first unit of a group this worker holds, else the first
            if u.group in holds[actor]:
                del queue[i]
                return u
        return queue.popleft()

    try:
        while queue or inflight:
            while idle and queue:
                actor = idle.pop()
                unit = take(actor)
                holds[actor].add(unit.group)
                inflight[actor.run.remote(asdict(unit))] = (unit, actor)
            progress.running = len(inflight)
            report(progress)
            ready, _ = ray.wait(list(inflight), num_returns=1)
            for ref in ready:
                unit, actor = inflight.pop(ref)
                try:
                    result = ray.get(ref)
                except RayActorError:  # the worker died: a fresh one takes its place, the unit runs again
                    holds.pop(actor, None)
                    fresh = remote.remote(threads)
                    holds[fresh] = set()
                    idle.append(fresh)
                    deaths[unit.name] = deaths.get(unit.name, 0) + 1
                    if deaths[unit.name] > retries:
                        failed[unit.name] = f"its worker died {deaths[unit.name]} times"
                        progress.failed += 1
                    else:
                        progress.retried += 1
                        queue.appendleft(unit)
                    continue
                except RayTaskError as exc:  # the unit raised: it would raise again
                    idle.append(actor)
                    cause = getattr(exc, "cause", None)
                    if isinstance(cause, RMuscleError) and len(pending) == 1:
                        raise cause from None  # one unit: its own error, as without Ray
                    failed[unit.name] = _one_line(exc)
                    progress.failed += 1
                    continue
                idle.append(actor)
                finished(unit, result)
        progress.running = 0
        report(progress)
    finally:
        for actor in list(holds):
            ray.kill(actor)
    return failed
