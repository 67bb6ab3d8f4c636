"""`rmuscle serve --pack-dir DIR --learn`: packs that grow from the robot's own successful episodes
(the paper's dynamic cache update, §8: unseen tasks run dense, successful episodes become
references, a task moves from dense to cached execution as its coverage improves).

The recorder hands every written episode to `Learner.offer`. Episodes reported successful wait per
instruction; once an instruction without a pack has `min_episodes` of them, or one with a pack has
any, a new version is built by `rmuscle build-pack` in a separate, low-priority process with one
torch thread (never on the inference thread): the first version from those episodes; later ones
from the served version plus the episodes that add coverage to it (`--admit thin`: scenes it has no
reference for or covers with thin clusters, best first, at most `batch`). The candidate is
validated by `rmuscle validate` in another such process, moved into DIR as
`<task>.v<N>.zarr`, and swapped into the server's `PackRegistry`; sessions take it up at their
next episode start. A failed build or validation leaves the served version as it is, and says why
in the log and in `events`. Every version stays in DIR (`rmuscle inspect` lists them: `runtime.pack.pack_versions`).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

from builders.build_pack import task_slug
from runtime.errors import BadInputError
from runtime.pack import Pack, PackError, open_pack, safe_task_name

log = logging.getLogger("rmuscle.learn")
CANDIDATES = ".candidates"


def pack_dir_packs(pack_dir: Path) -> tuple[list[Pack], dict[str, str]]:
    """Every pack directly in `pack_dir` (build leftovers and candidates skipped) → (the packs, {name: why} of
    those refused): one damaged pack never stops the others from being served."""
    pack_dir = Path(pack_dir)
    if not pack_dir.is_dir():
        raise BadInputError(f"--pack-dir {pack_dir} is not a directory; create it (it may start empty with --learn)")
    out, refused = [], {}
    for p in sorted(pack_dir.glob("*.zarr")):
        if ".tmp-" in p.name or ".old-" in p.name:
            continue
        try:
            out.append(open_pack(p))
        except (PackError, OSError, ValueError) as exc:
            refused[p.name] = str(exc).removeprefix(f"{p}: ")
            log.warning("--pack-dir: %s refused: %s", p.name, refused[p.name])
    return out, refused


@dataclass
class LearnEvent:
    instruction: str
    version: int | None  # the version put in service, None when none was
    ok: bool  # False: the build or validation failed (the served version stays)
    candidates: list[int]  # recorded episodes considered
    admitted: list[int] = field(default_factory=list)
    seconds: float = 0.0
    reason: str = ""


class Learner:
    def __init__(self, pack_dir: Path, recording: Path, registry, model_args: list[str], min_episodes: int = 2,
                 batch: int = 4, preset: str = "default", on_event: Callable[[LearnEvent], None] | None = None):
        if min_episodes < 1 or batch < 1:
            raise BadInputError("--learn-min-episodes and --learn-batch must be at least 1")
        self.pack_dir, self.recording, self.registry = Path(pack_dir), Path(recording), registry
        self.model_args, self.min_episodes, self.batch, self.preset = list(model_args), min_episodes, batch, preset
        self.on_event = on_event
        self.events: list[LearnEvent] = []
        self._pending: dict[str, list[int]] = {}  # instruction → successful episodes not yet considered
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue()
        self._queued: set[str] = set()
        self.idle = threading.Event()  # set while nothing is queued or building (tests wait on it)
        self.idle.set()
        self._thread = threading.Thread(target=self._loop, name="rmuscle-learn", daemon=True)
        self._thread.start()

    def offer(self, episode) -> None:
        """A written `RecordedEpisode` (the recorder calls this from its writer thread)."""
        if episode.success is not True:
            return
        with self._lock:
            self._pending.setdefault(episode.task, []).append(int(episode.index))
            if episode.task not in self._queued and self._ready(episode.task):
                self._queued.add(episode.task)
                self.idle.clear()
                self._queue.put(episode.task)

    def _ready(self, instruction: str) -> bool:
        need = 1 if self.registry.for_instruction(instruction) is not None else self.min_episodes
        return len(self._pending.get(instruction, [])) >= need

    def status(self) -> dict:
        with self._lock:
            return {"pending": {k: list(v) for k, v in self._pending.items() if v},
                    "events": [asdict(e) for e in self.events[-10:]]}

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()

    # -- the learner's thread (no torch here: the work runs in child processes) -------------------------
    def _loop(self) -> None:
        while True:
            instruction = self._queue.get()
            if instruction is None:
                return
            try:
                event = self._new_version(instruction)
            except Exception as exc:  # noqa: BLE001 - learning must never take the server down
                with self._lock:
                    tried = list(self._pending.get(instruction, []))
                self._consider(instruction, tried)  # not retried on the same episodes
                event = LearnEvent(instruction, None, False, tried, reason=f"{type(exc).__name__}: {exc}")
            with self._lock:
                self._queued.discard(instruction)
                self.events.append(event)
                if self._ready(instruction):
                    self._queued.add(instruction)
                    self._queue.put(instruction)
            (log.info if event.ok else log.warning)("learn: %s", _describe(event))
            if self.on_event:
                self.on_event(event)
            with self._lock:  # idle only once the event has been told: a waiter then sees it
                if not self._queued:
                    self.idle.set()

    def _new_version(self, instruction: str) -> LearnEvent:
        t0 = time.perf_counter()
        current = self.registry.for_instruction(instruction)
        with self._lock:
            candidates = sorted(set(self._pending.get(instruction, [])))
        version = current.version + 1 if current is not None else 1
        task = current.task if current is not None else task_slug(instruction)
        if not safe_task_name(task):  # open_pack refuses such packs; a name is never a path
            raise BadInputError(f"task {task!r} is not a plain name; rebuild that pack")
        name = f"{task}.v{version}.zarr"
        staging = _inside(self.pack_dir, self.pack_dir / CANDIDATES)
        staging.mkdir(parents=True, exist_ok=True)
        candidate = _inside(self.pack_dir, staging / name)
        final = _inside(self.pack_dir, self.pack_dir / name)
        if final.exists() or final.is_symlink():  # not ours to replace: another version of that number is there
            self._consider(instruction, candidates)
            return LearnEvent(instruction, None, False, candidates, seconds=time.perf_counter() - t0,
                              reason=f"{final.name} already exists in the pack directory; v{version - 1 if current else 0} "
                                     "stays in service (move that directory away to let learning go on)")
        build = ["build-pack", str(self.recording), "--out", str(candidate), "--task", instruction,
                 "--success-episodes", ",".join(map(str, candidates)), *self.model_args, "--json", "--overwrite"]
        build += (["--base", str(current.url), "--admit", "thin", "--max-new-episodes", str(self.batch)]
                  if current is not None else ["--preset", self.preset])
        rc, out, err = _run(build)
        if rc != 0:
            self._consider(instruction, candidates)  # a failed build is not retried on the same episodes
            shutil.rmtree(candidate, ignore_errors=True)
            covered = rc == 1 and "add no coverage" in err  # not a failure: the served version covers them
            return LearnEvent(instruction, None, covered, candidates, seconds=time.perf_counter() - t0,
                              reason=_last_line(err) or f"build-pack exited {rc}")
        admitted = json.loads(out).get("admitted", candidates)
        rc, out, err = _run(["validate", str(candidate), *self.model_args, "--min-entries", "1",
                             "--min-retrieval-share", "0", "--json"])
        self._consider(instruction, candidates)
        if rc != 0:
            shutil.rmtree(candidate, ignore_errors=True)
            failed = [c["name"] for c in json.loads(out)["checks"] if not c["ok"]] if out.strip().startswith("{") else []
            return LearnEvent(instruction, None, False, candidates, admitted, time.perf_counter() - t0,
                              f"validation failed ({', '.join(failed) or _last_line(err)}); v{version - 1 if current else 0} "
                              "stays in service")
        os.replace(candidate, final)
        self.registry.swap(open_pack(final))
        return LearnEvent(instruction, version, True, candidates, admitted, time.perf_counter() - t0,
                          f"v{version} in service from {len(admitted)} new episode(s)")

    def _consider(self, instruction: str, episodes: list[int]) -> None:
        with self._lock:
            left = [e for e in self._pending.get(instruction, []) if e not in set(episodes)]
            self._pending[instruction] = left


def _inside(root: Path, path: Path, refused: str = "not written") -> Path:
    """`path` if it resolves inside `root` (symlinks followed), else BadInputError: the learner writes only there."""
    real_root, real = Path(root).resolve(), Path(path).resolve()
    if real != real_root and real_root not in real.parents:
        raise BadInputError(f"{path} resolves to {real}, outside the pack directory {real_root}; {refused}")
    return Path(path)


def _run(args: list[str]) -> tuple[int, str, str]:
    """One `rmuscle` command in a child process at the lowest CPU priority with one torch thread."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    nice = [shutil.which("nice"), "-n", "19"] if shutil.which("nice") else []  # not preexec_fn: this process has threads
    r = subprocess.run([*nice, sys.executable, "-m", "rmuscle_cli.main", *args], capture_output=True, text=True, env=env)
    return r.returncode, r.stdout, r.stderr


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1].removeprefix("rmuscle: error: ") if lines else ""


def _describe(e: LearnEvent) -> str:
    return (f"{e.instruction!r}: {e.reason} ({e.seconds:.1f} s; candidates {e.candidates}"
            + (f", admitted {e.admitted}" if e.admitted else "") + ")")
