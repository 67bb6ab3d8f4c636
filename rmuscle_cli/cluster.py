"""`rmuscle cluster`: cluster recorded policy calls, report under-represented clusters, fill them.

    rmuscle cluster data/bottle --out report.json --plot clusters.png
    rmuscle cluster data/bottle --k 4 --fill --json
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import console, emit_json, err_console, progress_console

app = typer.Typer()


@app.command()
def cluster(
    dataset: Annotated[Path, typer.Argument(help="A LeRobotDataset v3: lerobot-record's, or rMuscle's.")],
    model: opt.Model = None,
    config: opt.Config = None,
    tokenizer: opt.Tokenizer = None,
    lerobot_version: opt.LeRobotVersion = None,
    dtype: opt.Dtype = opt.DtypeChoice.auto,
    call_every: opt.CallEvery = None,
    success_episodes: opt.SuccessEpisodes = None,
    failed_episodes: opt.FailedEpisodes = None,
    camera_map: opt.CameraMap = None,
    features: Annotated[str, typer.Option(help="'model' (ViT features at the retrieval layer) or 'image' (8x8 pooled RGB).")] = "model",
    k: Annotated[Optional[int], typer.Option(callback=opt.number(2, 64), help="Number of clusters (default: best silhouette in 2..8).")] = None,
    min_size: Annotated[Optional[int], typer.Option(callback=opt.number(1, 1_000_000), help="Clusters smaller than this are under-represented (default: half the mean size).")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Write the JSON report here.")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="Write a PNG of the 2-D projection here.")] = None,
    fill: Annotated[bool, typer.Option("--fill", help="Record more episodes aimed at under-represented clusters.")] = False,
    fill_episodes: Annotated[Optional[int], typer.Option(callback=opt.number(1, 10_000), help="Episodes per targeted region and round (default: as recorded).")] = None,
    seed: Annotated[int, typer.Option(callback=opt.number(0, opt.SEED_MAX), help="Seed for PCA/k-means.")] = 0,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Cluster policy calls by visual features; report sizes per region and task."""
    from runtime.jsonio import check_writable

    prep = opt.prepare(dataset, model, config, tokenizer, call_every, success_episodes, failed_episodes, camera_map,
                       needs_model=features == "model", lerobot_version=lerobot_version)
    for path, what in ((out, "report"), (plot, "plot")):
        if path is not None:
            check_writable(path, what)
    from builders import cluster as lib

    out_console = console(json_out)
    bundle, said = opt.load_model(prep, dtype) if features == "model" else (prep.model.model, {})
    source = prep.source
    with progress_console().status("clustering policy calls"):
        report, calls, x, labels = lib.analyse(dataset, k, features, bundle, seed, min_size, source)
    if fill and report.under_represented:
        with progress_console().status("recording episodes for under-represented clusters") as status:
            report, calls, x, labels = lib.fill(dataset, report, calls, labels, fill_episodes, features, bundle, seed,
                                                on_round=lambda r, regions: status.update(
                                                    f"fill round {r + 1}: recording in regions {regions}"))
    if out:
        lib.write_report(report, out)
    if plot:
        lib.plot(x, labels, report, plot)
    d = {**report.as_dict(), **said}
    for note in report.notes:  # what was inferred or chosen: said on stderr in either mode
        err_console.print(f"[dim]{note}[/]", highlight=False)
    if json_out:
        emit_json(d)
        return
    from rich.table import Table

    t = Table(title=f"{d['calls']} policy calls in {d['k']} clusters (threshold {d['threshold']})")
    for col in ("cluster", "size", "regions", "tasks", ""):
        t.add_column(col)
    for c in report.clusters:
        t.add_row(str(c.cluster), str(c.size), ", ".join(f"{r}:{n}" for r, n in c.regions.items()),
                  ", ".join(f"{k}:{n}" for k, n in c.tasks.items()), "[red]under-represented[/]" if c.under_represented else "")
    out_console.print(t)
    for f in report.fill:
        out_console.print(f"fill round {f['round'] + 1}: {f['episodes']} episodes in regions {f['regions']}")
