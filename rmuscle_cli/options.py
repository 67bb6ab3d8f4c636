"""Options shared by the commands that load a model or read a dataset (typer `Annotated` types),
and the two helpers that turn them into library arguments."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

Model = Annotated[str, typer.Option(help="'embedded' or a LeRobot pi05 checkpoint directory.")]
Config = Annotated[Optional[str], typer.Option(
    help="Named sizes (tiny, bench, pi05, …) for a checkpoint whose config.json names only LeRobot's variants.")]
Tokenizer = Annotated[Optional[Path], typer.Option(
    help="PaliGemma's SentencePiece tokenizer.model, for a checkpoint saved without one (LeRobot saves none).")]


SEED_MAX = 2**32 - 1


def number(lo: float | None = None, hi: float | None = None, lo_open: bool = False):
    """A typer callback: the option's value is a finite number in [lo, hi] ((lo, hi] with `lo_open`), checked
    before anything loads; NaN and infinities are refused (click's own ranges let NaN through)."""
    import math

    def check(ctx: typer.Context, param: typer.CallbackParam, value):
        if value is None or ctx.resilient_parsing:
            return value
        flag = param.opts[0] if param.opts else param.name
        if isinstance(value, float) and not math.isfinite(value):
            raise typer.BadParameter(f"{value} is not a finite number", param_hint=flag)
        below = lo is not None and (value <= lo if lo_open else value < lo)
        if below or (hi is not None and value > hi):
            left = "(" if lo_open else "["
            raise typer.BadParameter(f"{value} is outside {left}{lo if lo is not None else '-inf'}, "
                                     f"{hi if hi is not None else 'inf'}]", param_hint=flag)
        return value

    return check


class DtypeChoice(str, Enum):
    auto = "auto"
    float32 = "float32"
    bfloat16 = "bfloat16"


Dtype = Annotated[DtypeChoice, typer.Option(
    "--dtype", help="Precision the model runs in: auto = bfloat16 where the CPU multiplies bf16 natively "
                    "(AMX-BF16/AVX512-BF16), else float32. Norms, softmax and the flow update stay float32.")]
CallEvery = Annotated[Optional[int], typer.Option(
    callback=number(1, 10_000), help="Datasets rMuscle did not record: a policy call every N frames (default: the checkpoint's n_action_steps).")]
SuccessEpisodes = Annotated[Optional[str], typer.Option(
    help="Episodes that count as references, e.g. 0,2,5 or 0-3 (default: the successful ones, or all if none is known).")]
FailedEpisodes = Annotated[Optional[str], typer.Option(help="Episodes that do not count as references, e.g. 1,4.")]
CameraMap = Annotated[Optional[list[str]], typer.Option(
    help="DATASET_CAMERA=CHECKPOINT_CAMERA when the dataset names a camera differently; repeat per camera.")]


def say_precision(dtype: DtypeChoice | str = "auto") -> dict:
    """The precision a model runs in and why, said once on stderr → its JSON keys."""
    from rmuscle_cli.output import err_console
    from runtime.precision import resolve

    p = resolve(DtypeChoice(dtype).value)
    err_console.print(f"model precision: {p.describe()}", highlight=False, soft_wrap=True)
    return {"dtype": p.dtype, "dtype_reason": p.reason}


def bundle_from(model: str, config: str | None, tokenizer: Path | None, dtype: DtypeChoice | str = "auto"):
    """The model to run (said: its precision, on stderr) → (bundle, its precision's JSON keys)."""
    from runtime.policy import load_bundle

    bundle = load_bundle(model, config=config, tokenizer=tokenizer, dtype=DtypeChoice(dtype).value)
    return bundle, say_precision(dtype)  # once it loaded: a checkpoint refused is one line


def source_from(call_every: int | None, success_episodes: str | None, failed_episodes: str | None,
                camera_map: list[str] | None):
    from builders.episodes import CallSource, parse_camera_map, parse_episode_list

    return CallSource(call_every, parse_episode_list(success_episodes, "--success-episodes"),
                      parse_episode_list(failed_episodes, "--failed-episodes"), parse_camera_map(camera_map))


def api_key_from(key: str | None, key_file: Path | None) -> str | None:
    """The server's API key: --api-key (or RMUSCLE_API_KEY), or the first line of --api-key-file."""
    from runtime.errors import BadInputError

    if key_file is None:
        return key or None
    if key:
        raise BadInputError("--api-key (or RMUSCLE_API_KEY) and --api-key-file exclude each other; pick one")
    try:
        lines = key_file.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise BadInputError(f"cannot read the API key file {key_file} ({type(exc).__name__})") from exc
    if not lines or not lines[0].strip():
        raise BadInputError(f"the API key file {key_file} is empty; put the key on its first line")
    return lines[0].strip()
