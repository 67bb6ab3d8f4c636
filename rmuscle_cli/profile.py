"""`rmuscle profile DIR`: coverage curves, the chosen ρp/ρn, and optionally a quality–latency sweep.

    rmuscle profile data/bottle --out profile.json --plots plots/
    rmuscle profile data/bottle --compare data/stack --sweep --json
    rmuscle profile data/bottle --sweep --ray auto            # candidates and episodes as units on Ray

With --ray (or --work-dir) the fidelity candidates and the sweep's episodes run as units whose results
are written under the work folder (default: beside --out, PROFILE.work/) as each ends; --resume keeps them.
On a cluster the work folder must be storage every node reads.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import console, emit_json, err_console, progress_console

app = typer.Typer()


@app.command()
def profile(
    dataset: Annotated[Path, typer.Argument(help="A LeRobotDataset v3 (one task): lerobot-record's, or rMuscle's.")],
    model: opt.Model = None,
    config: opt.Config = None,
    tokenizer: opt.Tokenizer = None,
    lerobot_version: opt.LeRobotVersion = None,
    dtype: opt.Dtype = opt.DtypeChoice.auto,
    call_every: opt.CallEvery = None,
    success_episodes: opt.SuccessEpisodes = None,
    failed_episodes: opt.FailedEpisodes = None,
    camera_map: opt.CameraMap = None,
    out: Annotated[Path, typer.Option(help="Where to write profile.json.")] = Path("profile.json"),
    plots: Annotated[Optional[Path], typer.Option(help="Directory for the PNG figures.")] = None,
    coverage_p: Annotated[float, typer.Option(callback=opt.number(0, 1, lo_open=True), help="Target share of visual FFN output change.")] = 0.8,
    coverage_n: Annotated[float, typer.Option(callback=opt.number(0, 1, lo_open=True), help="Target share of neuron contribution.")] = 0.84,
    max_calls: Annotated[int, typer.Option(callback=opt.number(1, 100_000), help="Policy calls to profile (evenly spaced).")] = 200,
    compare: Annotated[Optional[Path], typer.Option(help="Another task's episodes, for cross-task neuron overlap.")] = None,
    sweep: Annotated[bool, typer.Option("--sweep", help="Also run closed-loop episodes per method.")] = False,
    sweep_episodes: Annotated[int, typer.Option(callback=opt.number(1, 10_000), help="Episodes per method in the sweep.")] = 8,
    fidelity_calls: Annotated[int, typer.Option(callback=opt.number(0, 10_000), 
        help="Held-out calls replayed cached at the chosen ratios and each preset (0: skip).")] = 12,
    max_error_vs_noise: Annotated[float, typer.Option(callback=opt.number(0, 100, lo_open=True), 
        help="Warn above this median cached-vs-dense action error, in units of the change a new flow noise makes.")] = 0.5,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
    ray: opt.Ray = None,
    workers: opt.Workers = None,
    unit_threads: opt.UnitThreads = None,
    resume: opt.Resume = False,
    work_dir: Annotated[Optional[Path], typer.Option(
        help="Where the units' scratch packs and results go (default with --ray or --resume: PROFILE.work beside --out).")] = None,
) -> None:
    """Measure coverage and choose the recomputation ratios for this model and workstation."""
    from runtime.jsonio import check_writable

    prep = opt.prepare(dataset, model, config, tokenizer, call_every, success_episodes, failed_episodes, camera_map,
                       lerobot_version=lerobot_version)
    if compare is not None:
        from builders.preflight import dataset_info

        dataset_info(compare)
    check_writable(out, "profile")  # before the minutes of compute
    if plots is not None:
        check_writable(plots, "plots directory", directory=True)
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from profiling.profile import profile as run, write

    c = console(json_out)
    bundle, said = opt.load_model(prep, dtype)
    source = prep.source
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), console=progress_console(), transient=True) as p:
        bars: dict[str, int] = {}

        def progress(what: str, i: int, n: int) -> None:
            if what not in bars:
                bars[what] = p.add_task(what, total=n)
            p.update(bars[what], completed=i, total=n)

        from builders.units import ray_address

        address = ray_address(ray)
        work = work_dir or (out.with_name(out.stem + ".work") if address or resume else None)
        prof = run(dataset, bundle, coverage_p, coverage_n, max_calls, compare, sweep_episodes if sweep else 0, plots, progress,
                   fidelity_calls, max_error_vs_noise, source, work=work, ray=address, resume=resume, workers=workers,
                   threads=unit_threads)
    write(prof, out)
    summary = {"rho_p": prof["rho_p"], "rho_n": prof["rho_n"], "choice": prof.get("choice"),
               "coverage_at_chosen": prof["coverage_at_chosen"],
               "coverage_at_default": prof["coverage_at_default"], "overlap": {k: prof["overlap"][k] for k in ("same_task", "different_task")},
               "calls": prof["calls"], "profile": str(out), "plots": prof.get("plots"),
               "sweep": prof["sweep"]["methods"] if prof["sweep"] else None, "fidelity": prof.get("fidelity"),
               "notes": prof.get("notes", []), **said}
    for note in prof.get("notes", []):  # what was inferred or chosen: said on stderr in either mode
        err_console.print(f"[dim]{note}[/]", highlight=False)
    if json_out:
        emit_json(summary)
        return
    cc, cd = prof["coverage_at_chosen"], prof["coverage_at_default"]
    c.print(f"profiled {prof['calls']} calls ({prof['pairs']} reference pairs) in {prof['seconds']:.0f} s → {out}")
    c.print(f"chosen ρp = [bold]{prof['rho_p']}[/] (covers {100 * cc['p']:.1f} % of output change; target "
            f"{100 * coverage_p:.0f} %), ρn = [bold]{prof['rho_n']}[/] (covers {100 * cc['n']:.1f} % of contribution; "
            f"target {100 * coverage_n:.0f} %)")
    c.print(f"at the default (0.4, 0.5): {100 * cd['p']:.1f} % / {100 * cd['n']:.1f} %   (paper: ≈80 % / 84.4 %)")
    o = prof["overlap"]
    if o["same_task"] is not None:
        diff = f", different tasks {100 * o['different_task']:.0f} %" if o["different_task"] is not None else ""
        c.print(f"neuron overlap: same task {100 * o['same_task']:.0f} %{diff}   (paper: 86 % vs 71 %)")
    fid = prof.get("fidelity")
    if fid:
        rows = ", ".join(f"{r['name']} ({r['rho_p']}, {r['rho_n']}) {r['error_vs_noise']:.2f}x"
                         + ("" if r["ok"] else " [red]fails[/]") for r in fid["ratios"])
        c.print(f"cached-vs-dense action error / noise spread on {fid['calls']} held-out calls: {rows}", highlight=False)
        choice = prof["choice"]
        if choice["reason"]:
            cc = choice["coverage_choice"]
            c.print(f"[yellow]warning:[/] the ratios meeting the coverage targets ({cc['rho_p']}, {cc['rho_n']}) fail "
                    "validate's fidelity check; " + (f"{out} holds the {choice['by']} instead: ρp = {choice['rho_p']}, "
                                                     f"ρn = {choice['rho_n']}" if choice["ok"] else "no candidate passes")
                    + f" ({choice['reason']})", highlight=False)
        picked = next((r for r in fid["ratios"] if (r["rho_p"], r["rho_n"]) == (prof["rho_p"], prof["rho_n"])), None)
        for w in picked["warnings"] if picked else []:
            c.print(f"[yellow]warning:[/] at ρp = {prof['rho_p']}, ρn = {prof['rho_n']}: {w}", highlight=False)
    if prof["sweep"]:
        from rich.table import Table

        t = Table(title="closed-loop sweep")
        for col in ("method", "success", "95 % CI", "avg calls", "median ms"):
            t.add_column(col)
        for name, r in prof["sweep"]["methods"].items():
            t.add_row(name, f"{100 * r['success_rate']:.0f} %", f"{100 * r['success_ci95'][0]:.0f}–{100 * r['success_ci95'][1]:.0f} %",
                      "–" if r["avg_calls"] is None else f"{r['avg_calls']:.1f}", f"{r['latency_ms']:.1f}")
        c.print(t)
