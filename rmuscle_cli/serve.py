"""`rmuscle serve --pack PACK…`: an openpi-protocol policy server with rMuscle's caches.

    rmuscle serve --pack packs/bottle.zarr --preset default
    rmuscle serve --pack a.zarr --pack b.zarr --host 0.0.0.0 --port 8000 --api-key "$KEY"
    rmuscle serve --dense                       # the baseline, no pack

An unmodified openpi-client `WebsocketClientPolicy(host, port)` drives it; `GET /healthz`
answers on the same port.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from rmuscle_cli.output import err_console, storage_options
from rmuscle_cli.presets import Preset
from runtime.errors import BadInputError

app = typer.Typer()


@app.command()
def serve(
    pack: Annotated[Optional[list[str]], typer.Option("--pack", help="Task pack path or URL; repeat for several.")] = None,
    model: Annotated[str, typer.Option(help="'embedded' or a LeRobot pi05 checkpoint directory.")] = "embedded",
    preset: Annotated[Optional[Preset], typer.Option(
        help="Ratios preset for every pack (default: each pack's own, those it was built with).")] = None,
    rho_p: Annotated[Optional[float], typer.Option(help="Explicit visual-row ratio (overrides the preset or the pack's).")] = None,
    rho_n: Annotated[Optional[float], typer.Option(help="Explicit neuron ratio (overrides the preset or the pack's).")] = None,
    dense: Annotated[bool, typer.Option("--dense", help="Serve the plain dense model (baseline).")] = False,
    host: Annotated[str, typer.Option(help="Address to bind; non-loopback needs --api-key.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port (0 picks a free one).")] = 8000,
    api_key: Annotated[Optional[str], typer.Option(help="Require 'Authorization: Api-Key KEY' from clients.")] = None,
    fallback_cosine: Annotated[Optional[float], typer.Option(
        help="Below this reference cosine an episode runs dense (default: each pack's calibrated threshold).")] = None,
    max_frame_mb: Annotated[float, typer.Option(help="Largest request frame accepted.")] = 16.0,
    seed: Annotated[int, typer.Option(help="Seed of the flow noise per session.")] = 0,
) -> None:
    """Serve a policy over websocket (openpi protocol), reusing task packs."""
    if not pack and not dense:
        raise BadInputError("give at least one --pack, or --dense for the baseline")
    import asyncio

    from rich.live import Live
    from rich.text import Text

    from runtime.deploy import DeployConfig
    from runtime.pack import open_pack
    from runtime.policy import load_bundle
    from runtime.ratios import PRESETS, Ratios
    from runtime.server import ServerConfig, build_server

    config = ServerConfig(host, port, api_key, int(max_frame_mb * (1 << 20)))
    with err_console.status("loading model and packs"):
        bundle = load_bundle(model)
        packs = [open_pack(p, storage_options(p)) for p in pack or []]
    base = PRESETS[preset.value] if preset else None
    source = f"preset {preset.value}" if preset else "pack"
    if rho_p is not None or rho_n is not None:
        source = "explicit" + (f" over preset {preset.value}" if preset else "")

    def served(p) -> Ratios:
        own = base or Ratios(*p.ratios)
        return Ratios(rho_p if rho_p is not None else own.rho_p, rho_n if rho_n is not None else own.rho_n)

    deploy = DeployConfig(fallback_cosine=fallback_cosine, dense=dense, pack_ratios={p.url: served(p) for p in packs},
                          ratios_source=source)
    live = Live(Text("waiting for clients"), console=err_console, refresh_per_second=4, transient=False)
    stats = {"calls": 0, "hits": 0}

    def on_call(out: dict) -> None:
        stats["calls"] += 1
        r = out.get("rmuscle", {})
        stats["hits"] += bool(r.get("hit"))
        live.update(Text(f"calls {stats['calls']}  hit rate {100 * stats['hits'] / stats['calls']:.0f} %  "
                         f"last {out['policy_timing']['infer_ms']:.1f} ms  ref {r.get('reference')}  "
                         f"cos {r.get('cosine') or 0:.3f}  fallback {r.get('fallback') or '-'}"))

    server = build_server(bundle, packs, deploy, config, seed=seed, on_call=on_call)
    if dense:
        mode = "dense"
    else:
        mode = "; ".join(f"{p['task']} at ρp={p['ratios']['rho_p']} ρn={p['ratios']['rho_n']} ({p['ratios_source']})"
                         for p in server.metadata["packs"])
    err_console.print(f"rmuscle serve: {bundle.source} ({bundle.cfg.name}), {len(packs)} pack(s): {mode}; "
                      f"ws://{host}:{port}  (GET /healthz)", highlight=False)
    with live:
        try:
            asyncio.run(server.serve())
        except KeyboardInterrupt:
            pass
