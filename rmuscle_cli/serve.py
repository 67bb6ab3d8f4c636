"""`rmuscle serve --pack PACK…`: an openpi-protocol policy server with rMuscle's caches.

    rmuscle serve --pack packs/bottle.zarr --preset default
    RMUSCLE_API_KEY=… rmuscle serve --pack a.zarr --pack b.zarr --host 0.0.0.0 --port 8000  # or --api-key-file F
    rmuscle serve --dense                       # the baseline, no pack
    rmuscle serve --dense --record data/served  # every call into a LeRobotDataset
    rmuscle serve --pack-dir packs/ --learn     # successful episodes grow the packs

An unmodified openpi-client `WebsocketClientPolicy(host, port)` drives it; `GET /healthz`
answers on the same port.
"""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import err_console, progress_console, storage_options
from rmuscle_cli.presets import Preset

app = typer.Typer()


class Calibrate(str, Enum):
    auto = "auto"
    on = "on"
    off = "off"


class Verify(str, Enum):
    sample = "sample"
    full = "full"
    none = "none"


@app.command()
def serve(
    pack: Annotated[Optional[list[str]], typer.Option("--pack", help="Task pack path or URL; repeat for several.")] = None,
    pack_dir: Annotated[Optional[Path], typer.Option(
        help="Serve every pack in this directory (the newest version of each task); --learn adds versions to it.")] = None,
    model: opt.PackModel = None,
    config: opt.Config = None,
    tokenizer: opt.Tokenizer = None,
    lerobot_version: opt.LeRobotVersion = None,
    dtype: opt.Dtype = opt.DtypeChoice.auto,
    preset: Annotated[Optional[Preset], typer.Option(
        help="Ratios preset for every pack (default: each pack's own, those it was built with).")] = None,
    rho_p: Annotated[Optional[float], typer.Option(callback=opt.number(0, 1, lo_open=True), help="Explicit visual-row ratio (overrides the preset or the pack's).")] = None,
    rho_n: Annotated[Optional[float], typer.Option(callback=opt.number(0, 1, lo_open=True), help="Explicit neuron ratio (overrides the preset or the pack's).")] = None,
    dense: Annotated[bool, typer.Option("--dense", help="Serve the plain dense model (baseline).")] = False,
    skip_steps: Annotated[int, typer.Option(callback=opt.number(0, 1_000), help=(
        "On hits, also skip this many denoising steps (they reuse the previous prediction): those where the "
        "reference's own prediction moved least, never a step group's anchor. X-VLA; 0: none."))] = 0,
    calibrate: Annotated[Calibrate, typer.Option(
        help="Time each cache against dense at the served ratios at start-up and run dense where it does not pay "
             "(auto: in bfloat16).")] = Calibrate.auto,
    verify: Annotated[Verify, typer.Option(
        help="At each pack's load, beyond checksums and ranges, rebuild entries from their stored inputs: sample (2 "
             "entries, about two dense calls per pack), full (every entry) or none.")] = Verify.sample,
    record: Annotated[Optional[Path], typer.Option(
        help="Append every served call to a LeRobotDataset v3 here (one episode per robot episode).")] = None,
    record_fps: Annotated[int, typer.Option(callback=opt.number(1, 1_000), help="The recording's frame rate (policy calls per second).")] = 10,
    learn: Annotated[bool, typer.Option(
        "--learn", help="Successful recorded episodes become new versions of their task's pack in --pack-dir.")] = False,
    learn_min_episodes: Annotated[int, typer.Option(callback=opt.number(1, 10_000), help="Successes before a task's first pack is built.")] = 2,
    learn_batch: Annotated[int, typer.Option(callback=opt.number(1, 10_000), help="At most this many new episodes per later version.")] = 4,
    host: Annotated[str, typer.Option(help="Address to bind; non-loopback needs --api-key.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(callback=opt.number(0, 65_535), help="Port (0 picks a free one).")] = 8000,
    api_key: Annotated[Optional[str], typer.Option(
        envvar="RMUSCLE_API_KEY", show_envvar=True,
        help="Require 'Authorization: Api-Key KEY' from clients. Prefer the environment variable or "
             "--api-key-file: a command line is visible to every local user.")] = None,
    api_key_file: Annotated[Optional[Path], typer.Option(
        help="Read the API key from this file (its first line).")] = None,
    fallback_cosine: Annotated[Optional[float], typer.Option(callback=opt.number(-1, 1), 
        help="Below this reference cosine an episode runs dense (default: each pack's calibrated threshold).")] = None,
    max_frame_mb: Annotated[float, typer.Option(callback=opt.number(0, 4_096, lo_open=True), help="Largest request frame accepted.")] = 16.0,
    max_sessions: Annotated[int, typer.Option(callback=opt.number(1, 1_024), 
        min=1, help="Concurrent sessions served; the next connection is refused in one line (HTTP 503).")] = 8,
    ping_interval: Annotated[float, typer.Option(callback=opt.number(0, 3600), help=(
        "Seconds between websocket keep-alive pings (0: none). A client that stops mid-frame cannot answer one."))] = 20.0,
    ping_timeout: Annotated[float, typer.Option(callback=opt.number(0, 3600), help=(
        "Seconds a ping waits for its pong before the connection is closed (0: for ever)."))] = 20.0,
    handshake_timeout: Annotated[float, typer.Option(callback=opt.number(0, 3600, lo_open=True), help=(
        "Seconds a client has to complete the websocket handshake."))] = 10.0,
    seed: Annotated[int, typer.Option(callback=opt.number(0, opt.SEED_MAX), help="Seed of the flow noise per session.")] = 0,
    camera_map: Annotated[Optional[list[str]], typer.Option(
        help="ROBOT_CAMERA=CHECKPOINT_CAMERA when the robot names a camera differently; repeat per camera.")] = None,
) -> None:
    """Serve a policy over websocket (openpi protocol), reusing task packs."""
    from builders.preflight import parse_camera_map
    from runtime.sources import check_model

    if model is not None:
        check_model(model, config, tokenizer, lerobot_version)  # from the files: refused before torch loads
    cameras = parse_camera_map(camera_map, left="ROBOT_CAMERA")
    import asyncio
    import logging

    from rich.live import Live
    from rich.logging import RichHandler
    from rich.text import Text

    from builders.serving import ServeOptions, assemble
    from runtime.server import ServerConfig

    config_ = ServerConfig(host, port, opt.api_key_from(api_key, api_key_file), int(max_frame_mb * (1 << 20)),
                           max_sessions=max_sessions, ping_interval_s=ping_interval, ping_timeout_s=ping_timeout,
                           handshake_timeout_s=handshake_timeout)
    opts = ServeOptions(model, config, tokenizer, list(pack or []), pack_dir, preset.value if preset else None, rho_p,
                        rho_n, dense, fallback_cosine, record, record_fps, learn, learn_min_episodes, learn_batch,
                        seed=seed, dtype=opt.DtypeChoice(dtype).value, calibrate=Calibrate(calibrate).value,
                        verify=Verify(verify).value, camera_map=cameras, lerobot_version=lerobot_version,
                        skip_steps=skip_steps)
    live = Live(Text("waiting for clients"), console=progress_console(), refresh_per_second=4, transient=False)
    stats = {"calls": 0, "hits": 0}

    def on_call(out: dict) -> None:
        stats["calls"] += 1
        r = out.get("rmuscle", {})
        stats["hits"] += bool(r.get("hit"))
        live.update(Text(f"calls {stats['calls']}  hit rate {100 * stats['hits'] / stats['calls']:.0f} %  "
                         f"last {out['policy_timing']['infer_ms']:.1f} ms  ref {r.get('reference')}  "
                         f"cos {r.get('cosine') or 0:.3f}  fallback {r.get('fallback') or '-'}"))

    with progress_console().status("loading model and packs"):
        serving = assemble(opts, config_, storage_options, on_call=on_call)
    handler = RichHandler(console=err_console, show_path=False)  # the server's, recorder's and learner's one-line logs
    rmuscle_log = logging.getLogger("rmuscle")
    rmuscle_log.addHandler(handler)
    rmuscle_log.propagate = False  # a root handler another library installed would print every line again
    meta = serving.server.metadata()
    if dense:
        mode = "dense"
    else:
        mode = "; ".join(f"{p['id']} at ρp={p['ratios']['rho_p']} ρn={p['ratios']['rho_n']} ({p['ratios_source']}), "
                         f"dense below cosine {p['fallback_cosine']:.3f} ({p['fallback_source']})"
                         for p in meta["packs"]) or "no pack yet (every instruction runs dense)"
    extra = (f"; recording into {record or opts.record}" if serving.recorder else "") + ("; learning" if learn else "")
    extra += "".join(f"; robot camera {r} is the checkpoint's {c}" for r, c in serving.bundle.spec.camera_map)
    extra += "".join(f"; {name} refused ({why})" for name, why in serving.refused.items())
    extra += "".join(f"; {a} not served ({b} serves its task: the newer version, or the first given)"
                     for a, b in serving.set_aside)
    extra += "".join(f"; {p['id']}: {n} cache off, slower than dense here (FFN {c[n]['cached_ms']:.1f} vs "
                     f"{c[n]['dense_ms']:.1f} ms)" for p in meta["packs"] if (c := p.get("calibration"))
                     for n in ("context", "action") if not c[n]["on"])
    def bound(bound_port: int) -> None:  # said once listening: `--port 0` names the port it got
        err_console.print(f"rmuscle serve: {serving.bundle.source} ({serving.bundle.cfg.name}, "
                          f"{serving.bundle.precision.describe()}, {opt.format_line(serving.bundle.format.as_dict())}), "
                          f"{len(meta['packs'])} pack(s): {mode}{extra}; "
                          f"ws://{host}:{bound_port}  (GET /healthz)", highlight=False)

    try:
        with live:
            asyncio.run(_serve_until_signalled(serving.server, bound))
    except KeyboardInterrupt:
        pass
    finally:
        serving.close()
        rmuscle_log.removeHandler(handler)
        rmuscle_log.propagate = True


async def _serve_until_signalled(server, on_bound=None) -> None:
    """Serve until SIGINT (Ctrl-C) or SIGTERM (`kill`, `docker stop`, systemd), then shut down cleanly
    (the recording is flushed). Installed here, so a serve started with SIGINT ignored (a background job
    of a non-interactive shell) still stops on it."""
    import asyncio
    import signal

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await server.serve(stop=stop, on_bound=on_bound)
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
