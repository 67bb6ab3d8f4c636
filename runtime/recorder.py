"""`rmuscle serve --record DIR`: every served call becomes a frame of a LeRobotDataset v3, one dataset
episode per robot episode, written through LeRobot's API off the inference thread.

A frame holds the observation as received (cameras under the checkpoint's names, native size),
the state, the prompt as the task, the chunk's first action as `action` and the whole chunk as
`rmuscle.action_chunk` ([chunk·action_dim], row-major), and the call's statistics: `rmuscle.call` (index in the episode),
`rmuscle.hit`, `rmuscle.reference`, `rmuscle.cosine`, `rmuscle.latency_ms`, and the episode's
outcome `rmuscle.success` (1, 0, or -1 when the robot never reported it). The dataset is what
`build-pack` reads, so a pack can be built from a recording alone.

An episode is buffered in memory while it runs and written when it ends (the next episode start,
the connection closing, or the robot's `episode_end` report): a SIGKILL loses at most the episodes
in progress and those not yet acknowledged (the server answers `recorded: true` only once the episode
is written and renamed into place), and each write is journalled (runtime.dataset), so the dataset
stays whole. The writer
thread runs at the lowest CPU priority and never touches torch.
"""

from __future__ import annotations

import concurrent.futures
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from runtime import __version__, dataset
from runtime.errors import BadInputError
from runtime.observation import Observation, ObservationSpec

log = logging.getLogger("rmuscle.recorder")
COLUMNS = ("rmuscle.call", "rmuscle.region", "rmuscle.episode_seed", "rmuscle.success", "rmuscle.hit",
           "rmuscle.reference", "rmuscle.cosine", "rmuscle.latency_ms", "rmuscle.action_chunk")


def served_features(image_shapes: dict[str, tuple[int, int, int]], state_dim: int, action_dim: int, chunk: int) -> dict:
    """The dataset schema of a served recording (cameras as the checkpoint names them)."""
    f = {f"observation.images.{c}": {"dtype": "image", "shape": tuple(s), "names": ["height", "width", "channels"]}
         for c, s in image_shapes.items()}
    f["observation.state"] = {"dtype": "float32", "shape": (state_dim,), "names": None}
    f["action"] = {"dtype": "float32", "shape": (action_dim,), "names": None}
    for name, dtype in (("rmuscle.call", "int64"), ("rmuscle.region", "int64"), ("rmuscle.episode_seed", "int64"),
                        ("rmuscle.success", "int64"), ("rmuscle.hit", "bool"), ("rmuscle.reference", "int64"),
                        ("rmuscle.cosine", "float32"), ("rmuscle.latency_ms", "float32")):
        f[name] = {"dtype": dtype, "shape": (1,), "names": None}
    # flat [chunk·action_dim]: LeRobot's statistics cannot aggregate a 2-D feature over episodes of one frame
    f["rmuscle.action_chunk"] = {"dtype": "float32", "shape": (chunk * action_dim,), "names": None}
    return f


@dataclass
class RecordedEpisode:
    index: int  # dataset episode index
    task: str
    success: bool | None
    frames: int
    hits: int
    seconds: float  # from the episode's first call to its end


@dataclass
class _Open:
    """One session's episode in progress."""

    frames: list[dict] = field(default_factory=list)
    shapes: dict[str, tuple] | None = None
    error: str | None = None  # set when a frame could not be recorded: the episode is dropped
    hits: int = 0
    started: float = field(default_factory=time.monotonic)


class Recorder:
    def __init__(self, root: Path, spec: ObservationSpec, action_dim: int, chunk: int, model: dict, fps: int = 10,
                 on_episode: Callable[[RecordedEpisode], None] | None = None):
        self.root, self.spec, self.action_dim, self.chunk, self.fps = Path(root), spec, action_dim, chunk, fps
        self.on_episode = on_episode
        self.meta = {"tool": "rmuscle", "version": __version__, "kind": "served",
                     "settings": {"cameras": list(spec.cameras), "state_dim": spec.state_dim, "action_dim": action_dim,
                                  "chunk": chunk, "fps": fps, **model}}
        self._lock_path = recording_lock(self.root)
        self.fixed_shapes = self._check_existing()
        self._take_lock()
        self._open: dict[object, _Open] = {}
        self._queue: queue.Queue = queue.Queue()
        self.stats = {"episodes_written": 0, "frames_written": 0, "episodes_dropped": 0, "write_errors": 0,
                      "last_error": None}
        self._thread = threading.Thread(target=self._write_loop, name="rmuscle-recorder", daemon=True)
        self._thread.start()

    # -- set-up ----------------------------------------------------------------------------------
    def _check_existing(self) -> dict[str, tuple] | None:
        """An existing dataset must be a served recording of this checkpoint's schema; → its image shapes."""
        root = self.root
        if root.exists() and not dataset.is_dataset(root):
            if root.is_dir() and not any(root.iterdir()):
                root.rmdir()
                return None
            raise BadInputError(f"--record {root} exists and is not a LeRobotDataset; choose a new directory")
        if not root.exists():
            return None
        dataset.recover_interrupted(root)
        if dataset.finished_episodes(root) == 0:
            return None  # metadata only (killed before its first episode): made afresh at the first write
        meta = dataset.read_meta(root) or {}
        features = json.loads((root / "meta" / "info.json").read_text()).get("features", {})
        mine = served_features({c: (0, 0, 3) for c in self.spec.cameras}, self.spec.state_dim, self.action_dim, self.chunk)
        diff = [k for k in mine if k not in features] + [
            k for k in ("observation.state", "action", "rmuscle.action_chunk") if k in features
            and tuple(features[k]["shape"]) != tuple(mine[k]["shape"])]
        if meta.get("kind") != "served" or diff:
            raise BadInputError(f"--record {root} holds a dataset of another schema ("
                                + (f"{', '.join(diff[:6])} differ" if diff else "not a served recording")
                                + "); record into a new directory")
        return {c: tuple(features[f"observation.images.{c}"]["shape"]) for c in self.spec.cameras}

    def _take_lock(self) -> None:
        """One writer per dataset: a second server, or `rmuscle label`, is refused while this one records."""
        try:
            fd = os.open(self._lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            pid = _read_pid(self._lock_path)
            if pid is not None and _alive(pid):
                raise BadInputError(f"{self.root} is being recorded by process {pid}; stop it or record elsewhere") from None
            self._lock_path.unlink(missing_ok=True)  # a killed server's
            fd = os.open(self._lock_path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)

    # -- the inference side (cheap: references to the arrays, no copies) ------------------------------
    def frame(self, session: object, obs: Observation, reply: dict, episode_seed: int = 0) -> str | None:
        """Append a served call to `session`'s episode → None, or why it cannot be recorded (the episode
        is then dropped, and the call is still answered)."""
        ep = self._open.setdefault(session, _Open())
        if ep.error:
            return ep.error
        shapes = {c: obs.images[c].shape for c in self.spec.cameras}
        want = ep.shapes or self.fixed_shapes or shapes
        if shapes != want:
            ep.error = (f"recording dropped this episode: camera frames changed size from {dict(want)} to {dict(shapes)} "
                        "(a dataset holds one size per camera)")
            return ep.error
        ep.shapes = shapes
        actions = np.asarray(reply["actions"], dtype=np.float32)
        stats = reply.get("rmuscle") or {}
        ep.hits += bool(stats.get("hit"))
        frame = {f"observation.images.{c}": obs.images[c] for c in self.spec.cameras}
        frame.update({
            "observation.state": obs.state, "action": actions[0], "rmuscle.action_chunk": actions.reshape(-1),
            "task": obs.prompt,
            "rmuscle.call": np.array([len(ep.frames)], np.int64), "rmuscle.region": np.array([-1], np.int64),
            "rmuscle.episode_seed": np.array([episode_seed], np.int64),
            "rmuscle.hit": np.array([bool(stats.get("hit"))]),
            "rmuscle.reference": np.array([-1 if stats.get("reference") is None else int(stats["reference"])], np.int64),
            "rmuscle.cosine": np.array([np.nan if stats.get("cosine") is None else stats["cosine"]], np.float32),
            "rmuscle.latency_ms": np.array([reply.get("policy_timing", {}).get("infer_ms", np.nan)], np.float32)})
        ep.frames.append(frame)
        return None

    def end(self, session: object, success: bool | None) -> int:
        """End `session`'s episode with its outcome (None: not reported) and queue it for writing → frames."""
        return self.end_written(session, success)[0]

    def end_written(self, session: object, success: bool | None) -> tuple[int, concurrent.futures.Future]:
        """As `end` → (frames, a future that turns True once the episode is in the dataset as LeRobot reads it,
        renamed into place, or False when it was not written). Acknowledge the robot only after it."""
        done: concurrent.futures.Future = concurrent.futures.Future()
        ep = self._open.pop(session, None)
        if ep is None or not ep.frames or ep.error:
            if ep is not None and ep.error:
                self.stats["episodes_dropped"] += 1
                log.warning("recording: %s", ep.error)
            done.set_result(False)
            return 0, done
        self._queue.put((ep, success, time.monotonic() - ep.started, done))
        return len(ep.frames), done

    def frames_in_progress(self, session: object) -> int:
        ep = self._open.get(session)
        return len(ep.frames) if ep else 0

    # -- the writer ----------------------------------------------------------------------------------
    def _write_loop(self) -> None:
        try:  # the writer yields to inference on a busy CPU (Linux: per-thread nice)
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
        except (AttributeError, OSError):
            pass
        while True:
            job = self._queue.get()
            if job is None:
                return
            ep, success, seconds, done = job
            written = False
            try:
                written = self._write(ep, success, seconds)
            finally:
                done.set_result(written)
                self._queue.task_done()

    def _write(self, ep: _Open, success: bool | None, seconds: float) -> bool:
        outcome = np.array([-1 if success is None else int(success)], np.int64)
        for f in ep.frames:
            f["rmuscle.success"] = outcome
        features = served_features(ep.shapes, self.spec.state_dim, self.action_dim, self.chunk)
        task, frames = str(ep.frames[0]["task"]), len(ep.frames)  # LeRobot's add_frame consumes the frames
        try:
            index = dataset.append_episode(self.root, features, self.fps, ep.frames, self.meta)
        except Exception as exc:  # noqa: BLE001 - a full disk or a LeRobot error must not stop serving
            self.stats["write_errors"] += 1
            self.stats["last_error"] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
            log.error("recording: an episode of %d frames was not written (%s)", frames, self.stats["last_error"])
            try:
                dataset.recover_interrupted(self.root)
            except OSError:
                pass
            return False
        if self.fixed_shapes is None:
            self.fixed_shapes = dict(ep.shapes)
        self.stats["episodes_written"] += 1
        self.stats["frames_written"] += frames
        if self.on_episode:
            try:
                self.on_episode(RecordedEpisode(index, task, success, frames, ep.hits, seconds))
            except Exception:  # noqa: BLE001 - a listener's bug must not stop the recording
                log.exception("recording: the episode listener failed")
        return True

    def flush(self) -> None:
        """Wait until every queued episode is written (tests, shutdown)."""
        self._queue.join()

    def close(self) -> None:
        """End every open episode (outcome unknown), write what is queued, release the dataset."""
        for session in list(self._open):
            self.end(session, None)
        self._queue.put(None)
        self._thread.join()
        self._lock_path.unlink(missing_ok=True)

    def health(self) -> dict:
        return {"dataset": self.root.name, **self.stats, "episodes_open": len(self._open),
                "episodes_pending": self._queue.unfinished_tasks}


def _read_pid(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def recording_lock(root: Path) -> Path:
    """The lock file a recording server holds beside `root`."""
    root = Path(root)
    return root.parent / f".{root.name}.rmuscle-recording.lock"


def assert_not_recording(root: Path) -> None:
    """Refuse to rewrite a dataset a live server is appending to."""
    lock = recording_lock(root)
    pid = _read_pid(lock) if lock.exists() else None
    if pid is not None and _alive(pid):
        raise BadInputError(f"{root} is being recorded by process {pid} (rmuscle serve --record); stop it first")
