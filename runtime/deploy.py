"""Deploy-time runtime (paper §4.2, §5): route → choose a reference → cached call → slide the window,
with the window's entries reconstructed in the gaps between calls.

* `PackIndex`: one pack's retrieval keys (unit-norm flattened ViT features), joint histories,
  entry coordinates and arm layout, loaded once per process.
* `PackStore`: one pack's reconstructed entries, shared by every session of the process. An entry is
  reconstructed once (a dense prefill on its compact inputs) and kept while a session's window holds
  it; the initial-state entries are pinned for every episode's first call.
* `Engine`: everything that runs the model (through its family's runner, runtime/runner.py), on one
  thread. One queue holds the calls, which go first, and the reconstruction and weight-gather jobs, which
  run in the gaps within the budget `N_prep = min{N_cand, ⌊M_free/M_entry⌋, ⌊(T_avl − T_trans)/T̄_rec⌋}`
  (memory over the whole process, pinned entries included). `step()` runs the next piece of work: a server's
  engine has a thread that does nothing else; an engine without one (tests, the evaluation) is stepped by
  its caller, through the same queue (`call`, and `settle` for the time the robot spends executing a chunk).
  Cache state is touched by the stepping thread only: no locks. Packs are checked when they are loaded or a
  new version is swapped in (`PackRegistry.admit`), never inside a robot's call.
* `CachedPolicy`: one robot's session: `infer(obs)` runs named steps (preprocess, route, retrieve, choose the
  entry with `choose_entry`, a pure function, run, follow the window, postprocess) and returns one frozen
  `CallReport` as the reply's `rmuscle` map. A reference not yet reconstructed
  makes that call dense; a scene unlike every reference (best cosine below the threshold) makes the
  rest of the episode dense. The same reference retrieved more often than the pack's longest episode
  has calls is a stall: the episode is reset and reported (`stalled`), and the evaluation counts it
  a failure, as the paper does.
"""

from __future__ import annotations

import collections
import concurrent.futures
import itertools
import logging
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from runtime.caches import Calibration
from runtime.errors import CacheEntryError, ServerFault
from runtime.family import runner_for
from runtime.observation import Observation
from runtime.pack import FamilyMismatch, Pack, PackError, config_mismatch, family_mismatch
from runtime.policy import Bundle, PolicyBase, padded_history
from runtime.ratios import Ratios
from runtime.retrieval import Match, cosine_topk, normalise_rows, rerank
from runtime import pack_schema as col

log = logging.getLogger("rmuscle.deploy")
SPOT_CHECK_ENTRIES = 2  # `verify="sample"`: an episode's first entry and one more, each one dense call (π0.5)


class EngineFailed(ServerFault):
    """The inference thread died: no call can run in this process (the server's fault, not the client's)."""


def _one_line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0][:160] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def normalise_prompt(text: str) -> str:
    return " ".join(text.strip().lower().replace("_", " ").split())


@dataclass
class DeployConfig:
    ratios: Ratios | None = None  # one set for every pack; None: each pack's own (those it was built with)
    top_t: int = 4  # T: candidate episodes / retrieval candidates
    lookahead: int = 4  # L: positions ahead kept per candidate episode (window T(L+1))
    fallback_cosine: float | None = None  # None: each pack's calibrated threshold (0.8 for packs without one)
    max_calls: int | None = None  # stall: one reference retrieved more often than this (default: longest episode)
    memory_cap_bytes: int = 2 << 30  # M_free is this cap minus every store's bytes, pinned entries included
    t_avl_ms: float = 1000.0  # time the robot executes a chunk (reconstruction interval)
    t_trans_ms: float = 0.0  # input transfer time (0 on CPU: compact inputs are already in host memory)
    dense: bool = False  # baseline: never use a pack
    use_context: bool = True  # Context Cache on hits (off: dense prefill; an ablation)
    use_action: bool = True  # Action Cache on hits (off: dense denoise; an ablation)
    # rMuscle with step skipping: on hits, this many denoising steps reuse the previous prediction, those where the
    # reference's own prediction moved least (never step 0 or a step group's anchor); families whose entries hold it
    skip_steps: int = 0
    max_prepared: int = 2  # entries per pack holding gathered expert weights (large: ~100 MB each on `bench`)
    pack_ratios: dict[str, Ratios] = field(default_factory=dict)  # per pack URL; before `ratios`
    ratios_source: str = "given"  # where `ratios`/`pack_ratios` came from, for the startup line and metadata
    # Time each cache's FFN against dense at each served ratio set, once, and run dense whichever does
    # not pay ("on" | "off" | "auto": on in bfloat16, where emulated GEMMs can make the masked path slower).
    calibrate: str = "auto"
    # Calibrations measured elsewhere (`Calibration.as_dict`s), used instead of timing here at their ratios: a
    # run's units take the driver's, so a timing decision never differs between the processes of one run.
    calibrated: tuple[dict, ...] = ()
    # At a pack's load, beyond its checksums and value ranges: "sample" rebuilds SPOT_CHECK_ENTRIES entries from
    # their stored inputs (π0.5: the masks, one dense call each; X-VLA: proprio and domain), "full" every entry,
    # "none" nothing (`serve --verify`; serve defaults to sample).
    verify: str = "none"

    def calibrating(self, precision: str) -> bool:
        if self.calibrate not in ("auto", "on", "off"):
            raise CacheEntryError(f"calibrate {self.calibrate!r}: choose auto, on or off")
        return self.calibrate == "on" or (self.calibrate == "auto" and precision == "bfloat16")

    def ratios_for(self, pack: Pack) -> tuple[Ratios, str]:
        """The ratios `pack` is served at and where they come from; refuses a ρn above the pack's own
        (its masks hold only that many neurons)."""
        ratios, source = self.pack_ratios.get(pack.url) or self.ratios, self.ratios_source
        if ratios is None:
            ratios, source = Ratios(*pack.ratios), "pack"
        own_p, own_n = pack.ratios
        if ratios.rho_n > own_n + 1e-9:
            raise CacheEntryError(f"rho_n {ratios.rho_n} ({source}) exceeds the {own_n} {pack.url} was built with "
                                  f"(its ratios: rho_p {own_p}, rho_n {own_n}); serve it at its own ratios (no --preset), "
                                  "choose a faster preset, or rebuild the pack")
        return ratios, source


class PackIndex:
    """One pack's retrieval keys, histories and entry coordinates, read once per process."""

    def __init__(self, pack: Pack, ratios: Ratios | None = None, arrays: dict[str, np.ndarray] | None = None):
        self.pack = pack
        self.ratios = ratios or Ratios(*pack.ratios)  # what this pack is served at
        n = pack.num_entries
        get = (lambda name: arrays[name]) if arrays is not None else pack.array  # already read by a check
        self.keys = arrays["retrieval_keys"] if arrays and "retrieval_keys" in arrays else normalise_rows(get(col.FEATURES))
        self.history = get(col.HISTORY)
        self.episode = get(col.EPISODE)
        self.step = get(col.STEP)
        self.initial = get(col.INITIAL)
        self.by_position = {(int(e), int(s)): i for i, (e, s) in enumerate(zip(self.episode, self.step))}
        self.max_calls = int(max(collections.Counter(self.episode.tolist()).values())) if n else 0
        self.instructions = {normalise_prompt(t) for t in pack.instructions}
        self.layout = pack.arm_layout
        self.history_len = pack.history_len
        self.fallback_cosine = pack.fallback_cosine

    @property
    def id(self) -> str:
        return self.pack.pack_id

    def position(self, episode: int, step: int) -> int | None:
        return self.by_position.get((int(episode), int(step)))

    def entries_of(self, episodes) -> np.ndarray:
        return np.isin(self.episode, list(episodes))


class PackRegistry:
    """The packs a server serves, one per task. `swap` puts in a newer version of a task's pack (or a
    first pack for a new task); sessions take it up when their next episode starts, so no episode
    changes packs midway and no connection drops. The learner swaps from its own thread. `admit`, once an engine
    serves the registry, checks a version before it is put in (the engine's load check, on its thread between
    calls), so a pack is never verified inside a robot's call."""

    def __init__(self, packs: list[Pack] = ()):
        self._lock = threading.Lock()
        self._by_task: dict[str, Pack] = {}
        self.admit = None  # pack → whether it may serve (Engine sets it)
        for p in packs:
            if p.task in self._by_task and self._by_task[p.task].version == p.version:
                continue  # the same task and version twice: the first given wins
            self.swap(p)
        # (pack given but not served, the pack served for its task instead): said at start-up, never silent
        self.set_aside = [(p.url, self._by_task[p.task].url) for p in packs if self._by_task[p.task] is not p]

    def packs(self) -> list[Pack]:
        with self._lock:
            return list(self._by_task.values())

    def swap(self, pack: Pack) -> bool:
        """Serve `pack` for its task if it is newer than the one served and `admit` lets it → whether it was put in
        (a version that fails the check leaves the served one in service)."""
        newer = lambda: (cur := self._by_task.get(pack.task)) is None or cur.version < pack.version  # noqa: E731
        with self._lock:
            if not newer():
                return False
        if self.admit is not None and not self.admit(pack):  # outside the lock: the check reads the registry
            return False
        with self._lock:
            if not newer():
                return False
            self._by_task[pack.task] = pack
            return True

    def current(self, task: str) -> Pack | None:
        with self._lock:
            return self._by_task.get(task)

    def for_instruction(self, text: str) -> Pack | None:
        """The pack that serves this instruction, if any (as sessions route prompts)."""
        p = normalise_prompt(text)
        return next((pack for pack in self.packs() if p in {normalise_prompt(t) for t in pack.instructions}), None)


# ----------------------------------------------------------------------------- the shared store
class PackStore:
    """One pack's reconstructed entries in this process, shared by every session's window. `held_bytes`
    (the family runner's) counts an entry with the gathered weights it holds (at most `max_prepared` do)."""

    def __init__(self, index: PackIndex, held_bytes):
        self.index = index
        self.held_bytes = held_bytes
        self.ready: dict = {}  # entry → its reconstructed ReferenceEntry (π0.5) or XVLAEntry
        self.holders: collections.Counter[int] = collections.Counter()  # entry → windows holding it
        self.pinned = {int(i) for i in np.flatnonzero(index.initial)}
        self.queued: set[int] = set()
        self.failed: set[int] = set()
        self.prepared: list[int] = []  # entries holding gathered weights, oldest first
        self.reconstructed = 0
        self.out_of_service: str | None = None  # why the pack no longer serves (it could not be read)
        self.last_failure: str | None = None  # the latest faulty entry and why (its calls run dense)

    def wanted(self, i: int) -> bool:
        return i in self.pinned or self.holders[i] > 0

    def hold(self, ids) -> None:
        self.holders.update(ids)

    def release(self, ids) -> None:
        """Drop one window's hold on `ids`; entries nobody holds leave memory (pinned ones stay)."""
        self.holders.subtract(ids)
        for i in set(ids):
            if self.holders[i] <= 0:
                del self.holders[i]
                if i not in self.pinned:
                    self.ready.pop(i, None)
                    if i in self.prepared:
                        self.prepared.remove(i)

    def note_prepared(self, i: int, keep: int) -> None:
        """Entry i now holds gathered weights: keep at most `keep` entries so."""
        if i in self.prepared:
            self.prepared.remove(i)
        self.prepared.append(i)
        while len(self.prepared) > keep:
            old = self.ready.get(self.prepared.pop(0))
            if old is not None:
                old._gathered.clear()

    def nbytes(self) -> int:
        return sum(self.held_bytes(e) for e in self.ready.values())

    def state(self) -> dict:
        return {"in_service": self.out_of_service is None, "out_of_service": self.out_of_service,
                "ready": len(self.ready), "queued": len(self.queued), "failed": len(self.failed),
                "last_failure": self.last_failure,
                "pinned": len(self.pinned), "held": len(self.holders), "prepared": len(self.prepared),
                "bytes": self.nbytes(), "reconstructed": self.reconstructed}


# ----------------------------------------------------------------------------- the engine
class Engine:
    """Runs the model on one thread: calls first, the stores' jobs in the gaps (see the module doc)."""

    def __init__(self, bundle: Bundle, cfg: DeployConfig, packs: list[Pack] | PackRegistry = (), threaded: bool = False):
        self.bundle, self.cfg = bundle, cfg
        self.runner = runner_for(bundle)  # the family's calls, reconstructions and gathers
        self.runner.check_skip_steps(cfg.skip_steps)
        self.registry = packs if isinstance(packs, PackRegistry) else PackRegistry(list(packs))
        self.stores: dict[str, PackStore] = {}
        self.jobs: collections.deque[tuple[str, PackStore, int]] = collections.deque()
        self.rec_ms: float | None = None  # T̄_rec, running mean
        self.entry_bytes: int | None = None  # M_entry, measured (estimated before the first reconstruction)
        self.sessions: dict[int, CachedPolicy] = {}
        self.out_of_service: dict[str, str] = {}  # pack URL → why it no longer serves (read by the metadata)
        self.calibrations: dict[Ratios, Calibration] = {}  # per served ratio set, when cfg.calibrating
        self._closed_totals: collections.Counter = collections.Counter()
        self._ids = itertools.count()
        self._calls: collections.deque = collections.deque()  # (fn, args, future): run before any job
        self._stepping: threading.Thread | None = None  # the thread inside `step` (a call's own calls run at once)
        self._cv = threading.Condition()
        self._stop = False
        self.failure: str | None = None  # why the thread died (then every call fails at once)
        self.dead = threading.Event()  # set when it did: the server stops and exits non-zero
        self._thread = threading.Thread(target=self._loop, name="rmuscle-infer", daemon=True) if threaded else None
        self._idle = threading.Event()
        self._idle.set()
        for p in self.registry.packs():
            self.store_for(p, refuse=True)
        self.registry.admit = self._admit
        self._snapshot = self._health()
        if self._thread:
            self._thread.start()

    # -- stores and budget ------------------------------------------------------------------------
    def store_for(self, pack: Pack, refuse: bool = False) -> PackStore | None:
        """The process's store of `pack`, made once after serve's start-up check of the pack (chunks,
        checksums, value ranges), its initial entries queued for reconstruction. A pack that fails the
        check raises with `refuse` (at start: the server refuses it); later (a learner's new version) it
        is taken out of service and its instructions run dense → None."""
        if pack.url in self.out_of_service:
            return None
        store = self.stores.get(pack.url)
        reason = family_mismatch(pack, self.bundle.family) if store is None else None
        if reason is not None:
            if refuse:
                raise FamilyMismatch(f"{pack.pack_id} ({pack.url}) {reason}")
            self._take_out_of_service(pack, None, reason)
            return None
        if store is None:
            differs = config_mismatch(pack, self.bundle.cfg)  # what the gathers and reconstructions index with
            if differs is not None:
                problems, arrays = [f"its model_config attribute does not describe this model ({differs})"], {}
            else:
                problems, arrays = pack.verify_for_serving()
                if not problems:
                    problems = self.runner.spot_check(pack, self._spot_entries(pack, arrays))
            if problems:
                reason = f"failed serve's check: {problems[0]}" + (f" (+{len(problems) - 1} more)" if len(problems) > 1 else "")
                if refuse:
                    raise PackError(f"{pack.pack_id} ({pack.url}) {reason}; `rmuscle validate` it, or rebuild it")
                self._take_out_of_service(pack, None, reason)
                return None
            index = PackIndex(pack, self.cfg.ratios_for(pack)[0], arrays)
            store = self.stores[pack.url] = PackStore(index, self.runner.held_bytes)
            del arrays
            self.calibration_for(store.index.ratios, pack)
            estimate = pack.entry_nbytes(4) * len(store.pinned)
            if estimate > self.cfg.memory_cap_bytes:
                raise CacheEntryError(f"{pack.pack_id}'s {len(store.pinned)} initial entries need about {estimate >> 20} MB, "
                                      f"over the {self.cfg.memory_cap_bytes >> 20} MB memory cap; raise the cap")
            self._queue(store, sorted(store.pinned), budgeted=False)
        return store

    def _admit(self, pack: Pack) -> bool:
        """A new version's load check, on the engine's thread between calls → whether it may serve (a closed engine
        serves nothing new)."""
        return not self._stop and self.call(self.store_for, pack) is not None

    def _spot_entries(self, pack: Pack, arrays: dict) -> list[int]:
        """The entries `cfg.verify` rebuilds at load: none, all, or an initial one and one seeded by the pack's id."""
        if self.cfg.verify not in ("none", "sample", "full"):
            raise CacheEntryError(f"verify {self.cfg.verify!r}: choose none, sample or full")
        if self.cfg.verify == "none":
            return []
        if self.cfg.verify == "full":
            return list(range(pack.num_entries))
        rng = np.random.default_rng(int.from_bytes(pack.pack_id.encode()[:8].ljust(8, b"\0"), "little"))
        first = int(np.flatnonzero(arrays[col.INITIAL])[0])
        return sorted({first, *rng.integers(pack.num_entries, size=SPOT_CHECK_ENTRIES - 1).tolist()})

    def calibration_for(self, ratios: Ratios, pack: Pack) -> Calibration | None:
        """Whether each cache pays at `ratios` here (measured once per ratio set: one model's packs share
        their shapes), or None when not calibrating."""
        if not self.cfg.calibrating(self.bundle.precision.dtype):
            return None
        if ratios not in self.calibrations:
            given = [c for c in map(Calibration.from_dict, self.cfg.calibrated) if c.ratios == ratios]
            self.calibrations[ratios] = given[0] if given else self.runner.calibrate(ratios, pack)
            log.info("cache calibration %s", self.calibrations[ratios].describe())
        return self.calibrations[ratios]

    def prune(self) -> None:
        """Drop the stores of packs no longer served (a learner put in a newer version) once no window holds them."""
        served = {p.url for p in self.registry.packs()}
        for url in [u for u, st in self.stores.items() if u not in served and not st.holders]:
            del self.stores[url]

    def used_bytes(self) -> int:
        return sum(s.nbytes() for s in self.stores.values())

    def budget(self, n_cand: int) -> int:
        """N_prep = min{N_cand, ⌊M_free/M_entry⌋, ⌊(T_avl − T_trans)/T̄_rec⌋}."""
        n = n_cand
        if self.entry_bytes:
            n = min(n, max(0, (self.cfg.memory_cap_bytes - self.used_bytes()) // self.entry_bytes))
        if self.rec_ms:
            n = min(n, max(0, int((self.cfg.t_avl_ms - self.cfg.t_trans_ms) // self.rec_ms)))
        return int(n)

    def _queue(self, store: PackStore, ids: list[int], budgeted: bool = True) -> tuple[list[int], list[int]]:
        """Queue reconstructions of `ids` not ready, queued or failed → (queued, deferred by the budget)."""
        entering = [i for i in ids if i not in store.ready and i not in store.queued and i not in store.failed]
        n = self.budget(len(entering)) if budgeted else len(entering)
        for i in entering[:n]:
            store.queued.add(i)
            self.jobs.append(("reconstruct", store, i))
        self._idle.clear()
        return entering[:n], entering[n:]

    def prefetch(self, store: PackStore, ids) -> None:
        """Gather the masked expert weights of the entries likely used next, in a gap."""
        for i in ids:
            if i is not None:
                self.jobs.append(("gather", store, int(i)))
        self._idle.clear()

    # -- jobs ---------------------------------------------------------------------------------------
    def _run_job(self) -> bool:
        """Run the oldest queued job → whether there was one."""
        if not self.jobs:
            self._idle.set()
            return False
        kind, store, i = self.jobs.popleft()
        if kind == "reconstruct":
            self._reconstruct(store, i)
        else:
            entry = store.ready.get(i)
            if entry is not None and i not in store.prepared:
                try:
                    self.runner.prepare(entry, store.index.ratios.rho_n)
                except Exception as exc:  # noqa: BLE001 - a bad entry must never take the thread down
                    self.entry_failed(store, i, f"its weight gather raised {_one_line(exc)}")
                else:
                    store.note_prepared(i, self.cfg.max_prepared)
        if not self.jobs:
            self._idle.set()
        return True

    def entry_failed(self, store: PackStore, i: int, reason: str) -> None:
        """Entry `i` is faulty (the pack's fault, never a client's): it serves no call again; the store's
        state (metadata, /healthz) counts it and the log says why."""
        store.failed.add(i)
        store.ready.pop(i, None)
        if i in store.prepared:
            store.prepared.remove(i)
        store.last_failure = f"entry {i}: {reason}"
        log.warning("entry %d of %s failed: %s; calls retrieving it run dense", i, store.index.id, reason)

    def _take_out_of_service(self, pack: Pack, store: PackStore | None, reason: str) -> None:
        """A pack that cannot be read serves no more calls: its instructions run dense, and say why."""
        self.out_of_service[pack.url] = reason
        if store is not None:
            store.out_of_service = reason
            store.ready.clear()
            store.queued.clear()
        log.error("pack %s taken out of service: %s; its instructions run dense", pack.pack_id, reason)

    def _reconstruct(self, store: PackStore, i: int) -> None:
        store.queued.discard(i)
        if not store.wanted(i) or i in store.ready or store.out_of_service:  # left every window while it waited
            return
        t = time.perf_counter()
        pack = store.index.pack
        try:
            stored = self.runner.read(pack, i)
        except Exception as exc:  # noqa: BLE001 - a damaged chunk or value: the pack can no longer be trusted
            self._take_out_of_service(pack, store, f"entry {i} cannot be read ({type(exc).__name__}: "
                                                   f"{str(exc).splitlines()[0][:160] if str(exc) else ''})")
            return
        try:
            entry = self.runner.rebuild(stored, pack.ratios[1], i)
        except Exception as exc:  # noqa: BLE001 - a bad entry must never reach a call: marked, logged, skipped
            self.entry_failed(store, i, f"its reconstruction raised {_one_line(exc)}")
            return
        ms = 1e3 * (time.perf_counter() - t)
        self.rec_ms = ms if self.rec_ms is None else 0.8 * self.rec_ms + 0.2 * ms
        self.entry_bytes = entry.nbytes()
        store.ready[i] = entry
        store.reconstructed += 1

    def settle(self, timeout_ms: float | None = None) -> bool:
        """Until the queued jobs are done, for at most `timeout_ms` (None: until none is left) → whether none is left.

        The time the robot spends executing a chunk: an evaluation whose robot executes instantly calls this after
        each call. The engine's thread runs the jobs in its gaps, and this waits; an engine without a thread has them
        run here, through the same `step`."""
        deadline = None if timeout_ms is None else time.perf_counter() + timeout_ms / 1e3
        if self._thread is not None:
            return self._idle.wait(None if deadline is None else max(0.0, deadline - time.perf_counter()))
        while self.jobs:
            if deadline is not None and time.perf_counter() >= deadline:
                return False
            self.step()
        return True

    # -- the queue ------------------------------------------------------------------------------------
    def submit(self, fn, *args) -> concurrent.futures.Future:
        """Queue fn(*args) to run on the engine's thread before any queued job. After `close` this raises; after
        the thread died the future fails at once (`EngineFailed`)."""
        if self._stop:
            raise RuntimeError("the engine is closed; make a new one")
        future: concurrent.futures.Future = concurrent.futures.Future()
        if self.failure is not None:
            future.set_exception(EngineFailed(self.failure))
            return future
        with self._cv:
            self._calls.append((fn, args, future))
            self._cv.notify()
        return future

    def call(self, fn, *args):
        """fn(*args) on the engine's thread, waited for: from that thread (a call inside a call) it runs at once;
        an engine without a thread steps its queue here until it has run (calls go first, so it runs next)."""
        if threading.current_thread() is self._stepping:
            return fn(*args)
        future = self.submit(fn, *args)
        while self._thread is None and not future.done():
            self.step()
        return future.result()

    def step(self) -> bool:
        """Run the next piece of work: the oldest queued call, else the oldest job → whether there was any. The one
        thing the engine's thread does in its loop (and a caller does for an engine without one)."""
        with self._cv:
            call = self._calls.popleft() if self._calls else None
        self._stepping = threading.current_thread()
        try:
            if call is None:
                if not self._run_job():  # jobs are only touched on the stepping thread
                    return False
                self._publish()
                return True
            fn, args, future = call
            if not future.set_running_or_notify_cancel():
                return True
            try:
                result, error = fn(*args), None
            except BaseException as exc:  # noqa: BLE001 - handed to the waiter
                result, error = None, exc
        finally:
            self._stepping = None
        try:
            self._publish()  # as of this call, before its waiter wakes
        finally:
            future.set_exception(error) if error is not None else future.set_result(result)
        return True

    def _loop(self) -> None:
        try:
            self._serve_loop()
        except BaseException as exc:  # noqa: BLE001 - a bug escaped a call's or a job's own handling
            self.failure = f"the inference thread stopped: {_one_line(exc)}"
            log.critical("%s; every call now fails and the server stops", self.failure, exc_info=True)
            with self._cv:
                waiting, self._calls = list(self._calls), collections.deque()
            for _, _, future in waiting:
                if future.set_running_or_notify_cancel():
                    future.set_exception(EngineFailed(self.failure))
            self._snapshot = {**self._snapshot, "status": "failed", "failure": self.failure}
            self.dead.set()

    def _publish(self) -> None:
        """The health snapshot other threads read (healthz), never the live state; an engine without a thread is
        read live by its one caller, so it keeps none."""
        if self._thread is not None:
            self._snapshot = self._health()

    # -- the thread ---------------------------------------------------------------------------------
    def _serve_loop(self) -> None:
        while True:
            with self._cv:
                while not self._calls and not self.jobs and not self._stop:
                    self._cv.wait()
                if self._stop and not self._calls:
                    return
            self.step()

    def close(self, wait: bool = True) -> None:
        """Stop the thread after the calls already submitted; `wait`: until it has ended (a job in progress
        finishes first)."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        if wait and self._thread is not None:
            self._thread.join(60)

    def shutdown(self, wait: bool = False) -> None:
        """As an executor's: the server stops its runner so, without waiting on a job in progress."""
        self.close(wait=wait)

    # -- sessions -----------------------------------------------------------------------------------
    def open_session(self, policy: CachedPolicy) -> int:
        sid = next(self._ids)
        self.sessions[sid] = policy
        return sid

    def close_session(self, sid: int) -> None:
        policy = self.sessions.pop(sid, None)
        if policy is not None:
            policy.release_window()
            self._closed_totals.update(policy.totals)

    def health(self) -> dict:
        """Sessions, memory against the cap, queued jobs, each store's state (with a thread: as of its last call or
        job, so reading it never races the engine's thread)."""
        return self._snapshot if self._thread is not None else self._health()

    def _health(self) -> dict:
        totals = [p.totals for p in self.sessions.values()] + [self._closed_totals]
        calls, hits = sum(t["calls"] for t in totals), sum(t["hits"] for t in totals)  # every session's, closed ones too
        live = [{"id": sid, **p.health(), "window": len(p.session.window)} for sid, p in self.sessions.items()]
        return {"sessions": len(self.sessions), "live_sessions": live, "bytes": self.used_bytes(),
                "memory_cap_bytes": self.cfg.memory_cap_bytes,
                "reconstruct_ms": self.rec_ms, "jobs": len(self.jobs), "calls": calls,
                "hit_rate": hits / calls if calls else None,
                "stores": {s.index.id: s.state() for s in self.stores.values()}}


# ----------------------------------------------------------------------------- choosing an entry
@dataclass
class Session:
    """One robot episode's retrieval state."""

    calls: int = 0
    fallback: str | None = None  # why the rest of this episode runs dense (a scene unlike every reference)
    candidates: list[int] = field(default_factory=list)  # T candidate episodes, chosen at the first call
    states: list[np.ndarray] = field(default_factory=list)
    window: list[int] = field(default_factory=list)  # entries this session holds in its store
    store: PackStore | None = None  # the store `window` is held in
    retrieved: collections.Counter = field(default_factory=collections.Counter)  # reference → times retrieved
    routes: dict = field(default_factory=dict)  # prompt → its store, fixed for the episode
    hits: int = 0
    stall_resets: int = 0


@dataclass(frozen=True)
class Choice:
    """What a call reuses: `use`, the best reference ready now (None: this call runs dense, `reason`
    says why); `match`, the best by the keys whether ready or not, which the window follows;
    `dissimilar`: the scene is unlike every reference, so the rest of the episode runs dense."""

    use: Match | None
    match: Match | None
    reason: str | None
    candidates: list[int]
    dissimilar: bool = False


def choose_entry(session: Session, index: PackIndex, ready, query: np.ndarray, history: np.ndarray, top_t: int,
                 threshold: float) -> Choice:
    """The reference a call reuses (paper §5, joint-history retrieval), a pure function of its inputs.

    The first call picks the T candidate episodes whose initial states look most like the scene; every
    call then retrieves among the candidates' entries, by visual cosine and the joint-history rerank.
    Dissimilarity is judged on the keys of every candidate entry, so an entry still being
    reconstructed never makes a scene look unfamiliar: that call runs dense and the episode keeps its
    chance."""
    if session.calls == 0 or not session.candidates:
        pool = index.initial.astype(bool)
        top, _ = cosine_topk(query, index.keys, top_t, pool)
        candidates = [int(index.episode[i]) for i in top]
    else:
        pool, candidates = index.entries_of(session.candidates), session.candidates
    idx, cos = cosine_topk(query, index.keys, int(pool.sum()), pool)  # every candidate row, best first, read once
    best = rerank(idx[:top_t], cos[:top_t], history, index.history, index.layout)
    if best is None:
        return Choice(None, None, "the pack holds no entry to compare with", candidates)
    if best.cosine < threshold:
        return Choice(None, best, f"best cosine {best.cosine:.3f} < {threshold:.3f}", candidates, dissimilar=True)
    now = np.array([int(i) in ready for i in idx], dtype=bool)
    usable = rerank(idx[now][:top_t], cos[now][:top_t], history, index.history, index.layout)
    if usable is None or usable.cosine < threshold:
        where = "initial entries" if session.calls == 0 else "the window's entries"
        return Choice(None, best, f"{where} not reconstructed yet (best reference {best.index})", candidates)
    return Choice(usable, best, None, candidates)


# ----------------------------------------------------------------------------- the session
@dataclass(frozen=True)
class Retrieved:
    """A call's retrieval: the choice (None: none was made) and why the call runs dense, if it does."""

    choice: Choice | None
    reason: str | None
    ms: float = 0.0


@dataclass(frozen=True)
class Use:
    """What a call runs with: the ready entry (None: dense) and its index, the caches calibration turned off, the
    caches it runs, and why it ran dense after all (a faulty entry)."""

    entry: object | None
    ref: int | None
    caches_off: list[str]
    context: bool
    action: bool
    fallback: str | None = None


@dataclass(frozen=True)
class CallReport:
    """What one call did; `as_wire()` is the reply's `rmuscle` map (keys as documented in README)."""

    pack: str | None
    hit: bool
    fallback: str | None
    ratios: dict | None
    reference: int | None = None
    cosine: float | None = None
    joint_distance: float | None = None
    episode: int | None = None
    step: int | None = None
    rows_recomputed: list[int] = field(default_factory=list)
    visual_rows: int = 0
    neurons_used: list[int] = field(default_factory=list)
    steps_skipped: list[int] = field(default_factory=list)  # denoising steps that reused the previous prediction
    retrieval_ms: float = 0.0
    manage_ms: float = 0.0
    gather_ms: float = 0.0
    stall_resets: int = 0
    stalled: bool = False
    window: dict | None = None
    cache: dict | None = None
    caches_off: list[str] = field(default_factory=list)  # caches calibration found slower than dense here

    def as_wire(self) -> dict:
        return asdict(self)


class CachedPolicy(PolicyBase):
    """rMuscle's deploy-time policy, one robot's session: `infer(obs)` → actions + timing + a `CallReport`.

    `engine` (shared by a server's sessions) runs the model; without one the session makes its own,
    synchronous, over `packs` (a list, or a `PackRegistry` whose newer versions it takes up at each
    episode start)."""

    name = "rmuscle"

    def __init__(self, bundle: Bundle, packs: list[Pack] | PackRegistry = (), cfg: DeployConfig | None = None,
                 seed: int = 0, engine: Engine | None = None):
        self.bundle, self.seed = bundle, seed
        self.engine = engine or Engine(bundle, cfg or DeployConfig(), packs)
        self._own_engine = engine is None
        self.cfg = self.engine.cfg
        self.runner = self.engine.runner
        self.sid = self.engine.open_session(self)
        self.totals = {"calls": 0, "hits": 0, "fallbacks": 0, "no_pack": 0, "stall_resets": 0}
        self.session = Session()
        self.reset()

    def warm(self, timeout_s: float | None = None) -> bool:
        """Until the queued work, every pack's initial-state entries first, is done (before episodes start)."""
        return self.engine.settle(None if timeout_s is None else 1e3 * timeout_s)

    def release_window(self) -> None:
        s = self.session
        if s.store is not None:
            s.store.release(s.window)
        s.window, s.store = [], None

    def reset(self) -> None:
        """A new episode: window released, retrieval state cleared, noise reseeded, packs routed afresh."""
        self.release_window()
        self.session = Session(stall_resets=self.session.stall_resets)
        self._gen = torch.Generator().manual_seed(self.seed)
        self.engine.prune()

    def close(self) -> None:
        self.engine.close_session(self.sid)
        if self._own_engine:
            self.engine.close()

    def settle(self, timeout_ms: float | None = None) -> bool:
        """Let the background work queued by the last call finish, for at most `timeout_ms` (None: the
        chunk's execution time, `t_avl_ms`): the robot executing the chunk."""
        return self.engine.settle(self.cfg.t_avl_ms if timeout_ms is None else timeout_ms)

    def route(self, prompt: str) -> tuple[Pack | None, PackStore | None]:
        """The pack serving `prompt` in this episode (a newer version waits for the next one) and its
        store; the store is None when the pack is out of service."""
        if self.cfg.dense:
            return None, None
        s = self.session
        if prompt not in s.routes:
            pack = self.engine.registry.for_instruction(prompt)
            s.routes[prompt] = (pack, self.engine.store_for(pack) if pack is not None else None)
        pack, store = s.routes[prompt]
        return pack, (store if store is not None and store.out_of_service is None else None)

    def infer(self, obs: Observation, episode_start: bool = False) -> dict:
        """One call, on the engine's thread (through its queue, as a server's calls are):
        preprocess → route → retrieve → choose the entry → run (cached or dense) → follow the window → postprocess,
        each step a function of the last one's values; the reply's `rmuscle` map is one `CallReport`, made once."""
        return self.engine.call(self._call, obs, episode_start)

    def _call(self, obs: Observation, episode_start: bool) -> dict:
        if episode_start:
            self.reset()
        t0 = time.perf_counter()
        front, noise = self.runner.front(obs), self.runner.noise(self._gen)  # SigLIP to the retrieval layer / Florence-2
        pack, store = self.route(obs.prompt)
        index = store.index if store is not None else None
        s = self.session
        s.states = (s.states + [obs.state.astype(np.float32)])[-(index.history_len if index else 1):]
        found = self._retrieve(pack, store, front.key)
        use = self._choose(found.choice, store)
        actions, stats, use = self._run(front, noise, use, store)
        stalled = self._account(use, store)
        window, manage_ms = self._follow(found.choice, store, stalled)
        s.calls += 1
        self.totals["calls"] += 1
        if stalled:
            s.stall_resets += 1
            self.totals["stall_resets"] += 1
            stalls = s.stall_resets
            self.reset()
            self.session.stall_resets = stalls
        m = found.choice.use or found.choice.match if found.choice is not None else None
        report = CallReport(
            pack=pack.pack_id if pack else None, hit=use.entry is not None, fallback=use.fallback or found.reason,
            ratios=asdict(index.ratios) if index else None,
            reference=m.index if m else None, cosine=m.cosine if m else None, joint_distance=m.joint_distance if m else None,
            episode=int(index.episode[m.index]) if m else None, step=int(index.step[m.index]) if m else None,
            rows_recomputed=stats.rows_recomputed, visual_rows=stats.visual_rows, neurons_used=stats.neurons_used,
            steps_skipped=stats.steps_skipped, retrieval_ms=found.ms, manage_ms=manage_ms, gather_ms=stats.gather_ms,
            stall_resets=self.session.stall_resets, stalled=stalled, window=window,
            cache=store.state() if store is not None else None, caches_off=use.caches_off)
        timing = {"vit_ms": front.front_ms, "prefill_ms": stats.prefill_ms, "denoise_ms": stats.denoise_ms,
                  "infer_ms": 1e3 * (time.perf_counter() - t0)}
        return {"actions": self.runner.finish(actions, obs)[0], "policy_timing": timing, "rmuscle": report.as_wire()}

    def _retrieve(self, pack: Pack | None, store: PackStore | None, query: np.ndarray) -> Retrieved:
        """The reference this call would reuse, or why it runs dense (no pack, out of service, the episode's scene
        unlike every reference)."""
        s = self.session
        if store is None:
            self.totals["no_pack"] += not self.cfg.dense
            if self.cfg.dense:
                return Retrieved(None, "dense baseline")
            if pack is not None:
                return Retrieved(None, f"pack {pack.pack_id} out of service ({self.engine.out_of_service.get(pack.url)})")
            return Retrieved(None, "no pack serves this instruction")
        if s.fallback is not None:
            return Retrieved(None, s.fallback)
        index, t = store.index, time.perf_counter()
        threshold = index.fallback_cosine if self.cfg.fallback_cosine is None else self.cfg.fallback_cosine
        choice = choose_entry(s, index, store.ready, query, padded_history(s.states, index.history_len), self.cfg.top_t,
                              threshold)
        s.candidates = choice.candidates
        if choice.dissimilar:
            s.fallback = choice.reason
            self.totals["fallbacks"] += 1
        return Retrieved(choice, choice.reason, 1e3 * (time.perf_counter() - t))

    def _choose(self, choice: Choice | None, store: PackStore | None) -> Use:
        """The ready entry the call reuses and the caches it runs: a cache calibration found slower than dense here
        runs dense."""
        entry = store.ready.get(choice.use.index) if choice is not None and choice.use is not None else None
        if entry is None:
            return Use(None, None, [], self.cfg.use_context, self.cfg.use_action)
        calib = self.engine.calibration_for(store.index.ratios, store.index.pack)
        off = [] if calib is None else [name for name, check, asked in (
            ("context", calib.context, self.cfg.use_context), ("action", calib.action, self.cfg.use_action))
            if asked and not check.pays]
        return Use(entry, choice.use.index, off, self.cfg.use_context and "context" not in off,
                   self.cfg.use_action and "action" not in off)

    def _run(self, front, noise: torch.Tensor, use: Use, store: PackStore | None):
        """The model: cached with the entry, else dense. An entry whose call raises is the pack's fault, never the
        client's: marked faulty, and this call runs dense → (actions, stats, the use that ran)."""
        ratios = store.index.ratios if store is not None else None
        try:
            actions, stats = self.runner.run(front, use.entry, ratios, noise, use.context, use.action,
                                             self.cfg.skip_steps if use.entry is not None else 0)
        except Exception as exc:  # noqa: BLE001 - with an entry: the pack's fault
            if use.entry is None:
                raise
            self.engine.entry_failed(store, use.ref, f"a call with it raised {_one_line(exc)}")
            use = Use(None, None, use.caches_off, use.context, use.action,
                      f"reference {use.ref} is faulty ({_one_line(exc)}); this call ran dense")
            actions, stats = self.runner.run(front, None, ratios, noise, use.context, use.action)
        return actions, stats, use

    def _account(self, use: Use, store: PackStore | None) -> bool:
        """Count a hit and keep its gathered weights → whether the episode stalled (the same reference retrieved
        more often than the pack's longest episode has calls)."""
        if use.entry is None:
            return False
        s = self.session
        s.hits += 1
        self.totals["hits"] += 1
        store.note_prepared(use.ref, self.cfg.max_prepared)
        s.retrieved[use.ref] += 1
        return s.retrieved[use.ref] > (self.cfg.max_calls or store.index.max_calls)

    def _follow(self, choice: Choice | None, store: PackStore | None, stalled: bool) -> tuple[dict | None, float]:
        """Slide the window to the best match and prefetch the next entry's weights → (window, ms)."""
        if choice is None or choice.match is None or self.session.fallback is not None or stalled:
            return None, 0.0
        t, index = time.perf_counter(), store.index
        window = self._slide(store, choice.match.index)
        ref = (choice.use or choice.match).index
        self.engine.prefetch(store, [index.position(int(index.episode[ref]), int(index.step[ref]) + 1), ref])
        return window, 1e3 * (time.perf_counter() - t)

    def _slide(self, store: PackStore, ref: int) -> dict:
        """Window: for each candidate episode, its position aligned with the match and the next L; the
        store keeps what stays, drops what leaves and reconstructs what enters, within the budget."""
        s, index = self.session, store.index
        step = int(index.step[ref])
        ids = [i for e in s.candidates or [int(index.episode[ref])] for d in range(self.cfg.lookahead + 1)
               if (i := index.position(e, step + d)) is not None]
        before = set(s.window)
        if s.store is not store:
            self.release_window()
        store.hold(ids)
        store.release(s.window)
        s.window, s.store = ids, store
        queued, deferred = self.engine._queue(store, ids)
        return {"retained": sorted(before & set(ids)), "released": sorted(before - set(ids)), "entering": queued,
                "deferred": deferred}

    def health(self) -> dict:
        t = self.totals
        return {"calls": t["calls"], "hit_rate": t["hits"] / t["calls"] if t["calls"] else None,
                "fallbacks": t["fallbacks"], "no_pack_calls": t["no_pack"], "stall_resets": t["stall_resets"]}
