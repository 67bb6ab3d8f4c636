"""`rmuscle validate PACK`: integrity, compatibility, coverage and fidelity checks.

    rmuscle validate packs/bottle.zarr
    rmuscle validate packs/bottle.zarr --model path/to/ckpt --min-action-cosine 0.99 --json

Exit 0 when every check passes, 1 with a report of each failure, 2 when the pack is unreadable.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from rmuscle_cli.output import console, emit_json, storage_options
from runtime.errors import CheckFailedError

app = typer.Typer()


@app.command()
def validate(
    pack: Annotated[str, typer.Argument(help="Pack path or fsspec URL.")],
    model: Annotated[str, typer.Option(help="Model the pack must match ('embedded' or a checkpoint).")] = "embedded",
    min_entries: Annotated[int, typer.Option(help="Entries needed per region and per cluster.")] = 2,
    fallback_cosine: Annotated[Optional[float], typer.Option(
        help="Cosine below which deploy falls back to dense (default: the pack's calibrated threshold).")] = None,
    min_retrieval_share: Annotated[float, typer.Option(help="Share of held-out calls that must find a reference.")] = 0.9,
    min_action_cosine: Annotated[float, typer.Option(help="Lowest cached-vs-dense action cosine allowed.")] = 0.98,
    min_gripper_agreement: Annotated[float, typer.Option(help="Lowest gripper open/close agreement allowed.")] = 0.95,
    fidelity_calls: Annotated[int, typer.Option(help="Held-out calls replayed for fidelity.")] = 12,
    max_error_vs_noise: Annotated[float, typer.Option(
        help="Largest median cached-vs-dense action error allowed, in units of the change a new flow noise makes.")] = 0.5,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Check a pack; exit 1 listing each failed check."""
    from profiling.validate import Thresholds, validate as run

    th = Thresholds(min_entries, fallback_cosine, min_retrieval_share, min_action_cosine, min_gripper_agreement, fidelity_calls,
                    max_error_vs_noise=max_error_vs_noise)
    out = console(json_out)
    with out.status("validating pack"):
        report = run(pack, model, th, storage_options(pack))
    if json_out:
        emit_json(report.as_dict())
    else:
        for c in report.checks:
            out.print(f"{'[green]pass[/]' if c.ok else '[red]FAIL[/]'}  {c.name:<20} {c.detail}")
    if not report.ok:
        names = ", ".join(c.name for c in report.failures())
        raise CheckFailedError(f"{pack}: {len(report.failures())} check(s) failed: {names}")
