"""Options shared by the commands that load a model or read a dataset (typer `Annotated` types),
and the two helpers that turn them into library arguments."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

Model = Annotated[Optional[str], typer.Option(
    help="'embedded', 'embedded-xvla', 'embedded-metaworld', 'embedded-groot' or a LeRobot pi05/xvla or Isaac-GR00T checkpoint directory (default: the model that recorded "
         "the dataset, else 'embedded').")]
PackModel = Annotated[Optional[str], typer.Option(
    help="'embedded', 'embedded-xvla', 'embedded-metaworld', 'embedded-groot' or a LeRobot pi05/xvla or Isaac-GR00T checkpoint directory (default: the "
         "model that built the packs, else 'embedded').")]
Config = Annotated[Optional[str], typer.Option(
    help="π0.5's named sizes (tiny, bench, pi05, …) for a checkpoint whose config.json names only LeRobot's variants "
         "(an X-VLA checkpoint's config.json records every size).")]
Tokenizer = Annotated[Optional[Path], typer.Option(
    help="The checkpoint's tokenizer when it was saved without one (LeRobot saves none): PaliGemma's SentencePiece "
         "tokenizer.model for π0.5, BART's tokenizer.json for X-VLA.")]
LeRobotVersion = Annotated[Optional[str], typer.Option(
    "--lerobot-version", help="0.4, 0.5 or 0.6: the LeRobot that wrote the checkpoint, for one whose files cannot "
                              "tell (default: told from its files; README 'Which LeRobot').")]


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


class WorkstationChoice(str, Enum):
    synthetic = "synthetic"
    metaworld = "metaworld"


Workstation = Annotated[WorkstationChoice, typer.Option(
    "--workstation", help="Where episodes run: synthetic (ours, numpy) or metaworld (MuJoCo's Meta-World, "
                          "LeRobot's conventions; headless needs MUJOCO_GL=egl).")]

Ray = Annotated[Optional[str], typer.Option(
    "--ray", envvar="RMUSCLE_RAY_ADDRESS", metavar="auto|ADDRESS",
    help="Run the independent units (packs, episodes, sweep points) on Ray: auto joins `ray start`'s instance or "
         "starts a local one over every core; an address joins that cluster. Needs pip install 'rmuscle[ray]'.")]
Workers = Annotated[Optional[int], typer.Option(callback=number(1, 100_000),
                                                help="Ray workers at most (default: one per CPU of the cluster).")]
UnitThreads = Annotated[Optional[int], typer.Option(
    "--unit-threads", callback=number(1, 1024),
    help="Threads each unit runs on, here and on every Ray worker (default: this machine's). Results are bit "
         "for bit the same for the same value, wherever the units ran.")]
Resume = Annotated[bool, typer.Option(
    "--resume", help="Keep the units a stopped run already wrote, run only the rest.")]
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


def say(line: str) -> None:
    """A choice the tool made for the user, said once on stderr (and kept for the command's --json)."""
    from rmuscle_cli.output import err_console

    err_console.print(line, highlight=False, soft_wrap=True)


@dataclass
class Prepared:
    """What a command knows before it imports torch: the dataset's metadata, how to read its calls, the model
    to run and the choices it made (said on stderr, listed in --json as `choices`)."""

    dataset: object  # builders.preflight.DatasetInfo (None: a pack's command)
    source: object  # builders.preflight.CallSource
    model: object  # builders.preflight.ModelChoice
    choices: list[str] = field(default_factory=list)
    origin: str = ""  # what recorded `model.recorded`: the dataset's or pack's path
    verb: str = "recorded"


def prepare(dataset: Path, model: str | None, config: str | None, tokenizer: Path | None, call_every: int | None = None,
            success_episodes: str | None = None, failed_episodes: str | None = None,
            camera_map: list[str] | None = None, arms: str | None = None, needs_model: bool = True,
            lerobot_version: str | None = None) -> Prepared:
    """Every check of a dataset command that needs no model (the dataset, the episodes, cameras and arm layout
    the options name, the model's files), before torch, transformers or lerobot are imported."""
    from builders.preflight import CallSource, dataset_info, parse_camera_map, parse_episode_list
    from runtime.sources import check_model

    source = CallSource(call_every, parse_episode_list(success_episodes, "--success-episodes"),
                        parse_episode_list(failed_episodes, "--failed-episodes"), parse_camera_map(camera_map))
    ds = dataset_info(dataset)
    ds.check_source(source)
    ds.check_arms(arms)
    choice = ds.choose_model(model, config, tokenizer, lerobot_version)
    if needs_model:
        check_model(choice.model, choice.config, choice.tokenizer, choice.lerobot_version)
    prep = Prepared(ds, source, choice, origin=str(ds.root))
    if choice.said and needs_model:
        prep.choices.append(choice.said)  # said when the model loads: a refusal before that stays one line
    return prep


def prepare_pack(attrs: dict, url: str, model: str | None, config: str | None, tokenizer: Path | None,
                 lerobot_version: str | None = None) -> Prepared:
    """A pack command's model: `--model`, else the one that built the pack; its files checked, the choice said."""
    from builders.preflight import pack_model
    from runtime.sources import check_model

    choice = pack_model(model, config, tokenizer, attrs, url, lerobot_version)
    check_model(choice.model, choice.config, choice.tokenizer, choice.lerobot_version)
    prep = Prepared(None, None, choice, origin=url, verb="built")
    if choice.said:
        prep.choices.append(choice.said)
    return prep


def unit_model(prep: Prepared, dtype: DtypeChoice | str, precision: str | None) -> dict:
    """A prepared model as a unit loads it (`builders.units.load_args`), its choices said here; `precision` the
    run's, once resolved (None: resolve it and say it now: every node runs in the driver's)."""
    from builders.units import load_args

    for line in prep.choices:
        say(line)
    m = prep.model
    return load_args(m.model, precision or say_precision(dtype)["dtype"], m.config, m.tokenizer, m.lerobot_version)


def load_model(prep: Prepared, dtype: DtypeChoice | str = "auto"):
    """The prepared model, loaded (said: its precision, and a recorded model whose weights changed since) →
    (bundle, the JSON keys of what was said)."""
    from runtime.policy import load_bundle
    from runtime.sources import EMBEDDED_NAMES

    m = prep.model
    for line in prep.choices:
        say(line)
    bundle = load_bundle(m.model, config=m.config, tokenizer=m.tokenizer, dtype=DtypeChoice(dtype).value,
                         lerobot_version=m.lerobot_version)
    said = say_precision(dtype)  # once it loaded: a checkpoint refused is one line
    if bundle.source not in EMBEDDED_NAMES:
        say(f"checkpoint: {format_line(bundle.format.as_dict())} ({bundle.format.evidence})")
    recorded = m.recorded or {}
    if recorded.get("model_fingerprint") and m.model == recorded["model"] \
            and recorded["model_fingerprint"] != bundle.fingerprint():
        line = (f"{m.model} has other weights than when it {prep.verb} {prep.origin} (fingerprint "
                f"{recorded['model_fingerprint']}, now {bundle.fingerprint()})")
        prep.choices.append(line)
        say(line)
    return bundle, {**said, "model": bundle.source, "lerobot_format": bundle.format.as_dict(), "choices": prep.choices}


def format_line(fmt: dict) -> str:
    """A checkpoint's LeRobot conventions (`LeRobotFormat.as_dict()`, as packs keep it) in a few words."""
    joints = fmt["relative_joints"]
    rel = "absolute actions" if joints is None else f"relative actions on {sum(joints)} of {len(joints)} joints"
    return f"LeRobot {fmt['version']} conventions, {rel}"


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
