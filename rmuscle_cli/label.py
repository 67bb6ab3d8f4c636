"""`rmuscle label DIR --episodes 3,5 --success|--failure`: set recorded episodes' outcomes after the fact.

    rmuscle label data/served --episodes 0,2 --success
    rmuscle label data/served --episodes 1 --failure --json

The dataset (one `rmuscle serve --record` or `rmuscle record` wrote) is rewritten atomically or not
at all; `build-pack` then takes the successful episodes as references.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rmuscle_cli.output import console, emit_json
from runtime.errors import BadInputError

app = typer.Typer()


@app.command()
def label(
    dataset: Annotated[Path, typer.Argument(help="A LeRobotDataset rMuscle recorded (serve --record, record).")],
    episodes: Annotated[str, typer.Option(help="Episode indices, e.g. 3,5 or 0-4.")],
    success: Annotated[bool, typer.Option("--success", help="Set the episodes' outcome to success.")] = False,
    failure: Annotated[bool, typer.Option("--failure", help="Set the episodes' outcome to failure.")] = False,
    json_out: Annotated[bool, typer.Option("--json", help="Print one JSON object only.")] = False,
) -> None:
    """Set the outcome of recorded episodes."""
    if success == failure:
        raise BadInputError("--success and --failure exclude each other; pass one" if success
                            else "say which outcome: --success or --failure")
    from builders.preflight import parse_episode_list
    from builders.label import label as run

    summary = run(dataset, parse_episode_list(episodes, "--episodes"), success)
    d = summary.as_dict()
    if json_out:
        emit_json(d)
        return
    console(False).print(f"episodes {d['episodes']} of {dataset}: {'success' if success else 'failure'} "
                         f"({d['frames']} frames, {d['files']} files rewritten)", highlight=False)
