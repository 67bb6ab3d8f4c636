"""`rmuscle validate PACK`: integrity, compatibility, coverage and fidelity checks.

    rmuscle validate packs/bottle.zarr
    rmuscle validate packs/bottle.zarr --model path/to/ckpt --min-action-cosine 0.99 --json
    rmuscle validate packs/*.zarr --ray auto        # several packs: one unit each, here or on Ray

Exit 0 when every check passes (warnings name measured figures whose meaning depends on the policy),
1 with a report of each failure, 2 when the pack is unreadable.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from rmuscle_cli import options as opt
from rmuscle_cli.output import console, emit_json, progress_console, storage_options
from runtime.errors import CheckFailedError

app = typer.Typer()


@app.command()
def validate(
    packs: Annotated[list[str], typer.Argument(metavar="PACK...", help="Pack paths or fsspec URLs.")],
    model: Annotated[Optional[str], typer.Option(
        help="Model the pack must match: 'embedded', 'embedded-xvla', 'embedded-metaworld', 'embedded-groot' or a checkpoint (default: the one that built it).")] = None,
    config: opt.Config = None,
    tokenizer: opt.Tokenizer = None,
    lerobot_version: opt.LeRobotVersion = None,
    dtype: opt.Dtype = opt.DtypeChoice.auto,
    min_entries: Annotated[int, typer.Option(callback=opt.number(0, 100_000), help="Entries needed per region and per cluster.")] = 2,
    fallback_cosine: Annotated[Optional[float], typer.Option(callback=opt.number(-1, 1), 
        help="Cosine below which deploy falls back to dense (default: the pack's calibrated threshold).")] = None,
    min_retrieval_share: Annotated[float, typer.Option(callback=opt.number(0, 1), help="Share of held-out calls that must find a reference.")] = 0.9,
    min_action_cosine: Annotated[float, typer.Option(callback=opt.number(-1, 1), help="Warn below this cached-vs-dense action cosine.")] = 0.98,
    min_gripper_agreement: Annotated[float, typer.Option(callback=opt.number(0, 1), help="Warn below this gripper open/close agreement.")] = 0.95,
    fidelity_calls: Annotated[int, typer.Option(callback=opt.number(1, 10_000), help="Held-out calls replayed for fidelity.")] = 12,
    max_error_vs_noise: Annotated[float, typer.Option(callback=opt.number(0, 100, lo_open=True), 
        help="Warn above this median cached-vs-dense action error, in units of the change a new flow noise makes.")] = 0.5,
    min_token_coverage: Annotated[float, typer.Option(callback=opt.number(0, 1), 
        min=0.0, max=1.0, help="Fail below this share of the visual FFN-output change recomputed at the pack's ρp.")] = 0.3,
    min_neuron_coverage: Annotated[float, typer.Option(callback=opt.number(0, 1), 
        min=0.0, max=1.0, help="Fail below this share of the expert contribution the pack's masks hold at its ρn.")] = 0.5,
    strict: Annotated[bool, typer.Option(
        "--strict", help="Fail (instead of warn) on the measured action figures: error vs noise, cosine, gripper.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
    ray: opt.Ray = None,
    workers: opt.Workers = None,
    unit_threads: opt.UnitThreads = None,
) -> None:
    """Check packs; exit 1 listing each failed check."""
    from profiling.validate import Thresholds, validate as run

    th = Thresholds(min_entries=min_entries, fallback_cosine=fallback_cosine, min_retrieval_share=min_retrieval_share,
                    min_action_cosine=min_action_cosine, min_gripper_agreement=min_gripper_agreement,
                    fidelity_calls=fidelity_calls, max_error_vs_noise=max_error_vs_noise,
                    min_token_coverage=min_token_coverage, min_neuron_coverage=min_neuron_coverage, strict=strict)
    out = console(json_out)
    from runtime.pack import open_pack

    if len(packs) > 1 or ray:
        return _validate_units(packs, model, config, tokenizer, lerobot_version, dtype, th, json_out, ray, workers,
                               unit_threads)
    pack = packs[0]
    opened = open_pack(pack, storage_options(pack))  # a pack that cannot be read is refused before the model loads
    prep = opt.prepare_pack(opened.attrs, pack, model, config, tokenizer, lerobot_version)
    bundle, said = opt.load_model(prep, dtype)
    with progress_console().status("validating pack"):
        report = run(pack, bundle, th, storage_options(pack), pack=opened)
    if json_out:
        emit_json({**report.as_dict(), **said})
    else:
        _print_checks(out, report.as_dict()["checks"])
    if not report.ok:
        raise CheckFailedError(_failed_line(pack, report.as_dict()["checks"]))


def _print_checks(out, checks: list[dict]) -> None:
    for c in checks:
        out.print(f"{'[green]pass[/]' if c['ok'] else '[red]FAIL[/]'}  {c['name']:<20} {c['detail']}", markup=True,
                  highlight=False)
        for w in c["warnings"]:
            out.print(f"[yellow]warn[/]  {c['name']:<20} {w}", highlight=False)
        if not c["ok"] and c["remedy"]:
            out.print(f"[cyan]fix[/]   {c['name']:<20} {c['remedy']}", highlight=False)


def _failed_line(pack: str, checks: list[dict]) -> str:
    failed = [c for c in checks if not c["ok"]]
    return f"{pack}: {len(failed)} check(s) failed: " + "; ".join(
        f"{c['name']} ({c['detail']}" + (f"; fix: {c['remedy']})" if c["remedy"] else ")") for c in failed)


def _validate_units(packs, model, config, tokenizer, lerobot_version, dtype, th, json_out: bool, ray, workers,
                    threads) -> None:
    """Each pack's checks as a unit (builders/units.py), here or on Ray; every pack is opened and its model
    chosen here first, so an unreadable pack is refused before any model loads."""
    from dataclasses import asdict
    from pathlib import Path

    from builders.units import Unit, ray_address, run_units, shared_path
    from rmuscle_cli.output import unit_progress
    from runtime.pack import open_pack

    units, precision = [], None
    for i, pack in enumerate(packs):
        opened = open_pack(pack, storage_options(pack))
        prep = opt.prepare_pack(opened.attrs, pack, model, config, tokenizer, lerobot_version)
        load = opt.unit_model(prep, dtype, precision)
        precision = load["dtype"]
        units.append(Unit(f"validate-{i:03d}-{Path(pack.rstrip('/')).name}", "profiling.validate:validate_unit", {
            "url": shared_path(pack), **load, "thresholds": asdict(th), "storage_options": storage_options(pack)},
            group=f"{load['model']}|{precision}"))
    with unit_progress("validating packs") as on_progress:
        reports = list(run_units(units, None, ray_address(ray), on_progress=on_progress, workers=workers,
                                 threads=threads).values())
    out = console(json_out)
    if json_out:
        emit_json({"ok": all(r["ok"] for r in reports), "packs": reports})
    else:
        for r in reports:
            out.print(f"[bold]{r['pack']}[/]", highlight=False)
            _print_checks(out, r["checks"])
    failed = [r for r in reports if not r["ok"]]
    if failed:
        raise CheckFailedError(f"{len(failed)} of {len(reports)} packs failed: "
                               + " | ".join(_failed_line(r["pack"], r["checks"]) for r in failed))
