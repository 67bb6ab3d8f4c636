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


class DtypeChoice(str, Enum):
    auto = "auto"
    float32 = "float32"
    bfloat16 = "bfloat16"


Dtype = Annotated[DtypeChoice, typer.Option(
    "--dtype", help="Precision the model runs in: auto = bfloat16 where the CPU multiplies bf16 natively "
                    "(AMX-BF16/AVX512-BF16), else float32. Norms, softmax and the flow update stay float32.")]
CallEvery = Annotated[Optional[int], typer.Option(
    min=1, help="Datasets rMuscle did not record: a policy call every N frames (default: the checkpoint's n_action_steps).")]
SuccessEpisodes = Annotated[Optional[str], typer.Option(
    help="Episodes that count as references, e.g. 0,2,5 or 0-3 (default: the successful ones, or all if none is known).")]
FailedEpisodes = Annotated[Optional[str], typer.Option(help="Episodes that do not count as references, e.g. 1,4.")]
CameraMap = Annotated[Optional[list[str]], typer.Option(
    help="DATASET_CAMERA=CHECKPOINT_CAMERA when the dataset names a camera differently; repeat per camera.")]


def bundle_from(model: str, config: str | None, tokenizer: Path | None, dtype: DtypeChoice | str = "auto"):
    from runtime.policy import load_bundle

    return load_bundle(model, config=config, tokenizer=tokenizer, dtype=DtypeChoice(dtype).value)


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
