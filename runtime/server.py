"""A websocket policy server speaking the openpi protocol, for rMuscle's deploy runtime.

Protocol (as openpi's `WebsocketPolicyServer`, so an unmodified `openpi-client` drives it):
on connect the server sends one binary msgpack frame of metadata; then each binary msgpack
request is one observation and gets one reply — binary msgpack with `actions`,
`server_timing` and `policy_timing` (plus `rmuscle`, this runtime's per-call statistics), or a
**text** frame naming what was wrong with the request. `GET /healthz` on the same port answers
JSON. Differences from openpi's server, on purpose: error frames are one line and never carry
tracebacks or internals; an API key, when set, is checked (and required to bind a non-loopback
address); frames are size-limited; inference runs on one worker thread (shared by all
sessions, which share the model anyway) so a slow call never freezes health checks or new
connections. Each connection is one robot session (its own
window and episode state); `episode_start: true` in a request starts a new episode.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import http
import ipaddress
import json
import logging
import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from runtime import __version__, codec
from runtime.errors import BadInputError, ObservationError, RMuscleError, ServerFault
from runtime.jsonio import json_default
from runtime.observation import Observation

log = logging.getLogger("rmuscle.server")
MAX_ERROR_CHARS = 300  # an error frame's message; inputs quoted in it are clipped to ~80 characters


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    api_key: str | None = None
    max_frame_bytes: int = 16 << 20
    max_sessions: int = 8  # connections beyond this are refused (HTTP 503), the open ones unaffected
    # A client that stops mid-frame cannot answer a ping (its pong waits behind the frame's missing bytes), so
    # the ping timeout also bounds how long a started frame may stall; 0 turns pings off.
    ping_interval_s: float = 20.0
    ping_timeout_s: float = 20.0
    handshake_timeout_s: float = 10.0  # the HTTP upgrade, and the first byte of it

    def __post_init__(self) -> None:
        if not _is_loopback(self.host) and not self.api_key:
            raise BadInputError(f"binding {self.host} exposes the policy beyond this machine; pass --api-key KEY "
                                "(better: RMUSCLE_API_KEY or --api-key-file, which ps does not show), or bind 127.0.0.1")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass
class ServerStats:
    connections: int = 0
    active: int = 0
    ended: int = 0  # connections whose clean-up is done (their policy closed on the runner)
    calls: int = 0
    errors: int = 0
    last_infer_ms: float | None = None
    last_error: str | None = None
    started: float = field(default_factory=time.time)
    _changed: threading.Condition = field(default_factory=threading.Condition, repr=False)

    def note(self, **delta: int) -> None:
        """Add to counters (e.g. active=-1) and wake whoever waits on them."""
        with self._changed:
            for name, d in delta.items():
                setattr(self, name, getattr(self, name) + d)
            self._changed.notify_all()

    def wait_for(self, predicate: Callable[[ServerStats], bool], timeout: float) -> bool:
        """Until `predicate(self)` holds (woken by `note`), for at most `timeout` seconds → whether it does."""
        with self._changed:
            return self._changed.wait_for(lambda: predicate(self), timeout)


class PolicyServer:
    """`policy_factory()` makes one policy per connection. Every policy is made, called and closed on
    one thread, `runner`'s (a deploy `Engine`, whose thread also reconstructs cache entries in the
    gaps; by default a thread of the server's own), so the event loop never runs the model and a
    slow call never freezes health checks or new connections."""

    def __init__(self, policy_factory: Callable[[], object], metadata: dict, config: ServerConfig,
                 health: Callable[[], dict] | None = None, on_call: Callable[[dict], None] | None = None,
                 recorder=None, spec=None, runner=None):
        self.factory, self.config, self.runner = policy_factory, config, runner
        self.metadata = metadata if callable(metadata) else (lambda: metadata)  # a dict, or made per connection
        self.health_fn = health or (lambda: {})
        self.on_call = on_call
        self.recorder = recorder  # runtime.recorder.Recorder: every served call into a LeRobotDataset
        self.stats = ServerStats()
        self.spec = spec or self.metadata()["_spec"]
        self._server = None
        self.bound_port: int | None = None
        self._run = None  # the runner while serving

    # -- HTTP side: health and authentication --------------------------------------------------
    def _process_request(self, connection, request):
        authorised = self._authorised(request)
        if request.path == "/healthz":
            failure = getattr(self.runner, "failure", None)
            body = {"status": "failed" if failure else "ok"}  # without the key (when one is set): alive, nothing more
            if authorised:
                body.update({"server": "rmuscle", "version": __version__, "connections": self.stats.active,
                             "calls": self.stats.calls, "errors": self.stats.errors, **self.health_fn()})
                if failure:
                    body.update(status="failed", failure=failure)
            resp = connection.respond(http.HTTPStatus.OK, json.dumps(body, default=json_default) + "\n")
            resp.headers["Content-Type"] = "application/json"
            return resp
        if not authorised:
            return connection.respond(http.HTTPStatus.UNAUTHORIZED, "missing or wrong API key\n")
        if self.stats.active >= self.config.max_sessions:
            return connection.respond(http.HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"server busy: {self.stats.active} sessions open (--max-sessions "
                                      f"{self.config.max_sessions}); try again later\n")
        return None

    def _authorised(self, request) -> bool:
        if not self.config.api_key:
            return True
        got = request.headers.get("Authorization", "")
        return hmac.compare_digest(got.encode(), f"Api-Key {self.config.api_key}".encode())

    # -- websocket side ------------------------------------------------------------------------------
    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self.stats.note(connections=1, active=1)
        policy = None
        try:
            await ws.send(codec.packb({k: v for k, v in self.metadata().items() if not k.startswith("_")}))
            prev_total = None
            while True:
                frame = await ws.recv()
                t0 = time.perf_counter()
                if policy is None:  # made with the first request, so opening never waits for a call in flight
                    policy = await self._on_runner(self.factory)
                reply = await self._answer(policy, frame)
                if isinstance(reply, str):
                    await ws.send(reply)
                    continue
                reply["server_timing"] = {"infer_ms": 1e3 * (time.perf_counter() - t0)}
                if prev_total is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total
                await ws.send(codec.packb(reply))
                prev_total = 1e3 * (time.perf_counter() - t0)
        except ConnectionClosed:
            pass  # the client went away, possibly mid-call: nothing to answer
        finally:
            self.stats.note(active=-1)
            try:
                if policy is not None:
                    if self.recorder is not None:
                        self.recorder.end(policy, None)  # a closed connection ends its episode, outcome unknown
                    try:
                        await self._on_runner(policy.close)  # its window's entries go back to the store
                    except ServerFault:
                        pass  # the engine died: nothing left to give back
            finally:
                self.stats.note(ended=1)

    async def _on_runner(self, fn, *args):
        return await asyncio.wrap_future(self._run.submit(fn, *args))

    async def _answer(self, policy, frame) -> dict | str:
        """One request → a reply dict, or a one-line error string (sent as a text frame)."""
        try:
            if isinstance(frame, str):
                raise BadInputError("requests must be binary msgpack frames, got a text frame")
            # decoded off the event loop, so /healthz and other sessions never wait on a large frame
            decoded = await asyncio.get_running_loop().run_in_executor(
                None, lambda: codec.unpackb(frame, max_bytes=self.config.max_frame_bytes))
            request = _str_keys(decoded)
            start, outcome = _episode_flags(request)
            if set(request) == {EPISODE_END}:  # the robot reports an outcome, and nothing else
                if self.recorder is None:
                    return {EPISODE_END: {"success": outcome, "frames": 0, "recorded": False}}
                frames, written = self.recorder.end_written(policy, outcome)
                # acknowledged once on disk as LeRobot reads it: a kill after this reply loses nothing acknowledged
                recorded = bool(await asyncio.wrap_future(written)) if frames else False
                return {EPISODE_END: {"success": outcome, "frames": frames, "recorded": recorded}}
            obs = Observation.from_wire(request, self.spec)
            if start and self.recorder is not None:
                self.recorder.end(policy, None)  # a new episode ends the one before, outcome unknown
            out = await self._on_runner(_infer, policy, obs, start)
            self.stats.calls += 1
            self.stats.last_infer_ms = out.get("policy_timing", {}).get("infer_ms")
            out["actions"] = np.asarray(out["actions"], dtype=np.float32)
            if self.recorder is not None:
                why = self.recorder.frame(policy, obs, out, episode_seed=int(getattr(policy, "seed", 0)))
                out.setdefault("rmuscle", {})["recording"] = why or "recorded"
                if EPISODE_END in request:
                    self.recorder.end(policy, outcome)
            if self.on_call:
                self.on_call(out)
            return out
        except ServerFault as exc:  # the server's own: said as such, never as the client's bad request
            self.stats.errors += 1
            self.stats.last_error = str(exc)[:MAX_ERROR_CHARS]
            return f"server error: {self.stats.last_error}"
        except RMuscleError as exc:
            self.stats.errors += 1
            msg = str(exc)
            msg = msg if len(msg) <= MAX_ERROR_CHARS else msg[: MAX_ERROR_CHARS - 1] + "…"  # never much of the input
            self.stats.last_error = msg
            return f"bad request: {msg}"
        except Exception:  # noqa: BLE001 - a bug: log it here, tell the client only that it happened
            self.stats.errors += 1
            log.error("inference failed:\n%s", traceback.format_exc())
            return "internal server error during inference (details are in the server log)"

    # -- lifecycle -----------------------------------------------------------------------------------
    async def serve(self, ready: threading.Event | None = None, stop: asyncio.Event | None = None,
                    on_bound: Callable[[int], None] | None = None) -> None:
        from websockets.asyncio.server import serve

        # Every call of every session on one thread: each thread that runs torch keeps an OpenMP team,
        # and several teams on a few cores slow each other's small ops.
        self._run = self.runner or concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="rmuscle-infer")
        try:
            c = self.config
            async with serve(self._handler, c.host, c.port, compression=None, max_size=2 * c.max_frame_bytes,
                             process_request=self._process_request, ping_interval=c.ping_interval_s or None,
                             ping_timeout=c.ping_timeout_s or None, open_timeout=c.handshake_timeout_s) as server:
                self._server = server
                self.bound_port = server.sockets[0].getsockname()[1]
                if on_bound is not None:
                    on_bound(self.bound_port)
                if ready is not None:
                    ready.set()
                await self._until_stopped(stop)
        finally:
            self._run.shutdown(wait=False)  # its thread and OpenMP team end with the server

    async def _until_stopped(self, stop: asyncio.Event | None) -> None:
        """Until `stop` is set, or raise `ServerFault` once the runner's thread has died (the process then
        exits non-zero instead of holding its port with nothing to answer)."""
        dead = getattr(self._run, "dead", None)
        stop = stop or asyncio.Event()
        while not stop.is_set():
            if dead is not None and dead.is_set():
                raise ServerFault(f"{self._run.failure}; restart serve (the log has the traceback)")
            try:
                await asyncio.wait_for(stop.wait(), 0.2)
            except asyncio.TimeoutError:
                pass


EPISODE_START, EPISODE_END = "episode_start", "episode_end"
EPISODE_PROTOCOL = {
    EPISODE_START: "true in a request: a new episode starts with this call (a new connection starts one too)",
    EPISODE_END: "{'success': true|false}: alone in a request (answered with an acknowledgement map, no actions), or "
                 "beside an observation (its call is the episode's last); an episode never reported is recorded "
                 "with an unknown outcome",
}


def _episode_flags(request: dict) -> tuple[bool, bool | None]:
    """`episode_start` (a bool) and `episode_end`'s success (a bool; None when absent), type-checked."""
    start = request.get(EPISODE_START, False)
    if not isinstance(start, (bool, np.bool_)):
        raise ObservationError(f"{EPISODE_START} must be true or false, got {type(start).__name__}")
    if EPISODE_END not in request:
        return bool(start), None
    end = request[EPISODE_END]
    if isinstance(end, dict):
        end = {(k.decode("utf-8", "replace") if isinstance(k, bytes) else k): v for k, v in end.items()}
    if not isinstance(end, dict) or "success" not in end or not isinstance(end["success"], (bool, np.bool_)):
        raise ObservationError(f"{EPISODE_END} must be a map {{\"success\": true|false}}")
    return bool(start), bool(end["success"])


def _infer(policy, obs: Observation, start: bool) -> dict:
    return policy.infer(obs, episode_start=start)


def _name_only(source) -> str:
    """A checkpoint's directory name, never its filesystem path (the metadata goes to every client)."""
    from pathlib import PurePath

    return PurePath(str(source)).name or str(source)


def _str_keys(d):
    if not isinstance(d, dict):
        raise ObservationError(f"observation must be a map, got {type(d).__name__}")
    out = {}
    for k, v in d.items():
        if isinstance(k, bytes):
            k = k.decode("utf-8", "replace")
        if not isinstance(k, str):
            raise ObservationError(f"observation keys must be strings, got {type(k).__name__}")
        out[k] = v
    return out


class BackgroundServer:
    """Runs a PolicyServer on its own event loop thread (tests, the demo, benchmarks)."""

    def __init__(self, server: PolicyServer):
        self.server = server
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self.error: ServerFault | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._stop = asyncio.Event()
        try:
            self._loop.run_until_complete(self.server.serve(self._ready, self._stop))
        except ServerFault as exc:  # the engine's thread died: serving ended by itself
            self.error = exc

    def __enter__(self) -> BackgroundServer:
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError("policy server did not start within 30 s")
        return self

    @property
    def url(self) -> str:
        return f"ws://{self.server.config.host}:{self.server.bound_port}"

    def __exit__(self, *exc) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)


def _common_ratios(served: list, deploy) -> dict | None:
    ratios = {(r.rho_p, r.rho_n) for r, _ in served} or ({(deploy.ratios.rho_p, deploy.ratios.rho_n)} if deploy.ratios else set())
    if len(ratios) != 1:
        return None
    (p, n), = ratios
    return {"rho_p": p, "rho_n": n}


def build_server(bundle, packs, deploy, config: ServerConfig, seed: int = 0, warm: bool = True,
                 on_call: Callable[[dict], None] | None = None, recorder=None,
                 health_extra: Callable[[], dict] | None = None) -> PolicyServer:
    """A server over one model: one `Engine` (one inference thread, one store per pack, shared by
    every session) and a `CachedPolicy` session per connection. `packs`: a list, or a `PackRegistry`
    that a learner adds versions to; `recorder`: a `runtime.recorder.Recorder` for `--record`."""
    from runtime.deploy import CachedPolicy, Engine, PackRegistry
    from runtime.observation import FORMS
    from runtime.pack import FingerprintMismatch, PackError, check_fingerprint

    registry = packs if isinstance(packs, PackRegistry) else PackRegistry(packs)
    for p in registry.packs():
        try:
            check_fingerprint(p, bundle.fingerprint(), bundle.family, bundle.cfg)
        except FingerprintMismatch as exc:  # to serve, a pack for another model is bad input (exit 2)
            raise PackError(str(exc)) from None
        deploy.ratios_for(p)  # refuses a ρn above a pack's own before anything serves
    engine = Engine(bundle, deploy, registry, threaded=True)
    if warm:
        engine.settle(60_000)  # every pack's initial entries, before the first connection

    def factory():
        return CachedPolicy(bundle, seed=seed, engine=engine)

    def packs_metadata() -> tuple[list[dict], dict | None]:
        rows, served = [], []
        for p in registry.packs():
            r, source = deploy.ratios_for(p)
            served.append((r, source))
            rows.append({"id": p.pack_id, "version": p.version, "task": p.task, "instructions": p.instructions,
                         "entries": p.num_entries, "built_dtype": p.precision,
                         "fallback_cosine": p.fallback_cosine if deploy.fallback_cosine is None else deploy.fallback_cosine,
                         "fallback_source": "--fallback-cosine" if deploy.fallback_cosine is not None else "the pack's calibration"
                         if (p.attrs.get("retrieval") or {}).get("fallback_cosine") is not None else "the paper's default",
                         "ratios": {"rho_p": r.rho_p, "rho_n": r.rho_n}, "ratios_source": source,
                         "calibration": c.as_dict() if (c := engine.calibrations.get(r)) is not None else None,
                         "in_service": p.url not in engine.out_of_service, "out_of_service": engine.out_of_service.get(p.url)})
        return rows, _common_ratios(served, deploy)

    def health() -> dict:
        state = dict(engine.health())  # a copy: the engine's snapshot is shared
        out = {"packs": [{"id": p.pack_id, "version": p.version, "in_service": p.url not in engine.out_of_service,
                          "out_of_service": engine.out_of_service.get(p.url)} for p in registry.packs()],
               "sessions": state["sessions"], "live_sessions": state.pop("live_sessions"), "hit_rate": state["hit_rate"],
               "cache": state}
        if engine.out_of_service:
            out["status"] = "degraded"  # a pack could not be read and serves no more calls
        if recorder is not None:
            out["recording"] = recorder.health()
        return {**out, **(health_extra() if health_extra else {})}

    cfg = bundle.cfg

    def metadata() -> dict:
        rows, common = packs_metadata()
        return {
            "server": "rmuscle", "version": __version__, "model": _name_only(bundle.source), "model_family": bundle.family,
            "model_config": cfg.name,
            "model_fingerprint": bundle.fingerprint(),
            "dtype": bundle.precision.dtype, "dtype_reason": bundle.precision.reason,
            "lerobot_format": bundle.format.as_dict(),  # what the checkpoint's LeRobot does at a call
            "observation_spec": bundle.spec.as_dict(), "observation_forms": FORMS,
            "camera_map": dict(bundle.spec.camera_map),  # robot camera → checkpoint camera (`serve --camera-map`)
            "action_spec": {"shape": [cfg.chunk_size, bundle.action_dim], "dtype": "float32"},
            "packs": rows,
            # One set for every pack when they agree (null when they differ); each pack's entry says its own.
            "ratios": common, "dense": deploy.dense,
            "cache": {"window": deploy.top_t * (deploy.lookahead + 1), "fallback_cosine": deploy.fallback_cosine},
            "episode_protocol": EPISODE_PROTOCOL,
            "recording": {"dataset": recorder.root.name} if recorder is not None else None,
            **bundle.meta.get("serve_metadata", {}),  # what a family adds (GR00T: the embodiment served)
        }

    return PolicyServer(factory, metadata, config, health=health, on_call=on_call, recorder=recorder, spec=bundle.spec,
                        runner=engine)
