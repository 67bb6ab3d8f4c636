"""`rmuscle demo`: the whole method on the embedded policy, end to end, on this machine.

    rmuscle demo                       # report in reports/demo/
    rmuscle demo --eval-episodes 20 --json

Records reference episodes with the embedded policy, clusters them, profiles the ratios, builds
and validates a task pack, serves it (and a dense baseline) over websocket, runs closed-loop
episodes through both, and prints the table.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import console, emit_json, progress_console

app = typer.Typer()


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Report folder (episodes, pack, profile.json, plots, table).")] = Path("reports/demo"),
    task: Annotated[str, typer.Option(help="Task family (rmuscle record --list-tasks).")] = "bottle_to_pad",
    episodes_per_region: Annotated[int, typer.Option(callback=opt.number(1, 1_000), help="Reference episodes per workspace region.")] = 2,
    eval_episodes: Annotated[int, typer.Option(callback=opt.number(1, 10_000), help="Closed-loop episodes per method.")] = 8,
    seed: Annotated[int, typer.Option(callback=opt.number(0, opt.SEED_MAX), help="Base seed.")] = 0,
    chunk_seconds: Annotated[float, typer.Option(callback=opt.number(0, 60), 
        help="Seconds the simulated robot takes to execute each chunk (a real one: chunk/fps), in which the "
             "server's background work fills its window.")] = 0.2,
    dtype: opt.Dtype = opt.DtypeChoice.auto,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Run record → cluster → profile → build-pack → validate → serve → evaluate on the embedded policy."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from builders.workstation import task as check_task
    from profiling.demo import run_demo

    check_task(task)
    from runtime.jsonio import check_writable

    check_writable(out, "report folder", directory=True)  # before minutes of compute
    c = console(json_out)
    opt.say_precision(dtype)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=progress_console(), transient=True) as p:
        bars: dict[str, int] = {}

        def progress(what: str, i: int, n: int) -> None:
            if what not in bars:
                bars[what] = p.add_task(what, total=n)
            p.update(bars[what], completed=i, total=n)

        result = run_demo(out, task, episodes_per_region, eval_episodes, seed, progress, chunk_seconds,
                          opt.DtypeChoice(dtype).value)
    if json_out:
        emit_json(result)
        return
    from rich.table import Table

    t = Table(title=f"rMuscle demo: {task}, {eval_episodes} episodes per method through the websocket server")
    for col in ("method", "success", "calls per success", "median ms", "p90 ms", "speedup", "hits", "bench ms", "bench speedup"):
        t.add_column(col, justify="left" if col == "method" else "right")
    for r in result["table"]:
        t.add_row(r["method"], f"{100 * r['success_rate']:.0f} %", "–" if r["avg_calls"] is None else f"{r['avg_calls']:.1f}",
                  f"{r['latency_median_ms']:.1f}",
                  f"{r['latency_p90_ms']:.1f}", f"{r['speedup']:.2f}x", f"{100 * r['hit_rate']:.0f} %",
                  f"{r['bench_latency_ms']:.0f}", f"{r['bench_speedup']:.2f}x")
    c.print(t)
    v = ", ".join(f"{k} {'[green]pass[/]' if ok else '[red]fail[/]'}" for k, ok in result["validation"].items())
    c.print(f"pack: {result['pack_entries']} entries at the Default preset (the profile chose ρp={result['profile']['rho_p']} "
            f"ρn={result['profile']['rho_n']}); validation: {v}", highlight=False)
    for w in result["validation_warnings"]:
        c.print(f"[yellow]validation warning[/] ({w}); the table above is the closed-loop answer", highlight=False)
    c.print("tiny-model latency is dominated by per-op overheads; 'bench' columns replay calls at real π0.5 layer widths")
    c.print(f"model precision: {result['dtype']} ({result['dtype_reason']})", highlight=False)
    c.print(f"report: {result['report']}/ (table.md, table.json, profile.json, plots/) in {result['seconds']:.0f} s")
