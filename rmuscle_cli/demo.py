"""`rmuscle demo`: run the embedded policy end to end and print what it did.

    rmuscle demo                # embedded tiny model, 5 calls on generated observations
    rmuscle demo --calls 20 --json
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from rmuscle_cli.output import console, emit_json
from runtime.errors import BadInputError

app = typer.Typer()


@app.command()
def demo(
    model: Annotated[str, typer.Option(help="'embedded' or a LeRobot pi05 checkpoint directory.")] = "embedded",
    config: Annotated[Optional[str], typer.Option(help="Named sizes for a checkpoint (tiny, bench, pi05).")] = None,
    calls: Annotated[int, typer.Option(help="Policy calls to time (after one warm-up).")] = 5,
    seed: Annotated[int, typer.Option(help="Seed for observations and flow noise.")] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Run the policy on generated observations; print the action chunk and timings."""
    if calls < 1:
        raise BadInputError(f"--calls must be at least 1, got {calls}")
    from rich.progress import Progress
    from rich.table import Table

    from profiling.demo import run_demo

    out = console(json_out)
    with Progress(console=out, transient=True) as progress:
        task = progress.add_task("policy calls", total=calls)
        result = run_demo(model, config, calls, seed, on_call=lambda i: progress.advance(task))
    if json_out:
        emit_json(result.as_dict())
        return
    out.print(f"[bold]model[/] {result.model} ([cyan]{result.config}[/]), {result.calls} calls")
    chunk = Table(title="action chunk (first 5 steps, first 7 dims)")
    for j in range(min(7, result.actions.shape[1])):
        chunk.add_column(f"a{j}", justify="right")
    for row in result.actions[:5]:
        chunk.add_row(*(f"{v:+.3f}" for v in row[:7]))
    out.print(chunk)
    timing = Table(title="timing per call (ms)")
    timing.add_column("phase")
    timing.add_column("median", justify="right")
    timing.add_column("p90", justify="right")
    for phase, s in result.timing_ms.items():
        timing.add_row(phase.removesuffix("_ms"), f"{s['median']:.2f}", f"{s['p90']:.2f}")
    out.print(timing)
