"""`rmuscle inspect PACK`: what a task pack holds, without loading its arrays' bulk.

    rmuscle inspect packs/bottle.zarr
    rmuscle inspect s3://bucket/bottle.zarr --json | jq .entries
"""

from __future__ import annotations

from typing import Annotated

import typer

from rmuscle_cli.output import console, emit_json, storage_options

app = typer.Typer()


@app.command()
def inspect(
    pack: Annotated[str, typer.Argument(help="Pack path or fsspec URL.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Summarise a pack: task, entries, episodes, regions/clusters, ratios, fingerprint, sizes."""
    from runtime.pack import open_pack, pack_summary

    s = pack_summary(open_pack(pack, storage_options(pack)))
    if json_out:
        emit_json(s)
        return
    from rich.table import Table

    t = Table(title=f"task pack {s['pack']}", show_header=False)
    t.add_column(style="bold")
    t.add_column()
    mb = lambda b: f"{b / 1e6:.2f} MB"  # noqa: E731
    rows = [
        ("format", f"{s['format']} v{s['format_version']}"), ("task", f"{s['task']} — “{s['instructions'][0]}”"),
        ("entries", f"{s['entries']} from {s['episodes']} episodes ({s['initial_entries']} initial-state)"),
        ("regions", ", ".join(f"{r}: {n}" for r, n in s["regions"].items())),
        ("clusters", ", ".join(f"{c}: {n}" for c, n in s["clusters"].items())),
        ("ratios", f"ρp = {s['rho_p']}, ρn = {s['rho_n']}, groups {s['groups']}"),
        ("model", f"{s['model_family']} {s['model_config']} ({s['model_fingerprint']})"
                  + (f", feature layer {s['feature_layer']}" if s["feature_layer"] is not None else "")
                  + f", built in {s['precision']}"),
        ("lerobot", _format_row(s["lerobot_format"])),
        ("size on disk", f"{mb(s['bytes'])} ({s['bytes_per_entry'] / 1e3:.1f} kB per entry)"),
        ("deploy window", f"{s['window_entries']} entries ≈ {mb(s['window_bytes_fp32'])} fp32 / {mb(s['window_bytes_bf16'])} bf16"),
        ("created", f"{s['created']} by rmuscle {s['tool_version']}"),
        ("version", f"{s['id']}" + (f" (from {s['parent']})" if s["parent"] else "")),
        ("arms", f"{s['arm_layout']['spec']}" + (f", active {s['arm_layout']['active']}" if s["arm_layout"]["active"] is not None else "")),
        ("versions here", ", ".join(f"v{v['version']} {v['pack']} ({v['entries']} entries)" for v in s["versions"])),
    ]
    for k, v in rows:
        t.add_row(k, v)
    console(False).print(t)


def _format_row(f: dict | None) -> str:
    """The built model's LeRobot conventions in one line (runtime/lerobot_format.py)."""
    if not f:
        return "not recorded (a pack built before rMuscle told LeRobot versions apart)"
    from rmuscle_cli.options import format_line

    return (f"{format_line(f)}: state prompt {f['state_prompt']}, pad {f['pad_value']}, embedding {f['embedding']} "
            f"({f['evidence']})")
