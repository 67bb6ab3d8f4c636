"""The model families rMuscle runs, and the one registry that recognises them.

A family is a package `runtime/<name>/` (config, model, checkpoint, preprocess, caches, runner) and one module,
`runtime/<name>/family.py`, whose `FAMILY` object declares it: how its checkpoints are recognised and loaded,
its pack schema, its retrieval key and runner, its training loss and baselines' settings, its named configs and
its embedded policy. Everything outside the family packages asks that object, never a name or a class.
Adding a family is a new package and one line in `REGISTRY` (docs/adding_a_family.md).

This module imports no torch: the command line recognises a checkpoint and refuses a bad one before any
tensor library loads.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from runtime.errors import BadInputError, CheckpointError

# name (a LeRobot config.json's `type`, a pack's `model_family`) → the module declaring it: one line per family
REGISTRY = {
    "pi05": "runtime.pi05.family",
    "xvla": "runtime.xvla.family",
    "groot": "runtime.groot.family",
}


class Family:
    """What one model family declares; a family module subclasses it and exports an instance as `FAMILY`."""

    name: str  # LeRobot's policy `type`, and a pack's `model_family`
    label: str  # how a person reads it ("π0.5")
    embedded: str  # the `--model` name of its embedded policy
    embedded_dir: Path  # where that policy's checkpoint lies
    # embedded policies trained on other workstations: workstation → (its `--model` name, its checkpoint directory)
    embedded_at: dict[str, tuple[str, Path]] = {}
    tokenizer: Path  # the tokenizer shipped for its tiny configs (runtime/assets)
    tiny_config: str  # seconds on a CPU: tests and small checkpoints
    bench_config: str  # cache benches on 2 cores
    embedded_config: str  # the named config its embedded policy was trained at
    embedded_recipe: dict  # examples/train_embedded.py's defaults for it
    nirvana_prefix: int  # NIRVANA's reused denoise steps (paper §6.1)
    skips_steps: bool = False  # its entries hold the reference's per-step predictions (DeployConfig.skip_steps)
    takes_config: bool  # whether `--config NAME` applies to its checkpoints (else config.json records every size)
    pack_schema: dict[str, tuple[str, tuple[str, ...]]]  # its pack columns → (dtype, shape); runtime/pack.py
    pack_sizes: tuple[str, ...]  # the `sizes` attributes its packs record
    pack_attrs: tuple[str, ...]  # root attributes its packs require beyond the common ones
    model_types: tuple[str, ...] = ()  # config.json `model_type`s that name it where there is no LeRobot `type`
    weights_files: tuple[str, ...] = ("model.safetensors",)  # any one of them holds (or indexes) its weights

    # -- embedded policies ---------------------------------------------------------------------------
    def embedded_names(self) -> tuple[str, ...]:
        """Every `--model` name of this family's shipped policies."""
        return (self.embedded, *(name for name, _ in self.embedded_at.values()))

    def embedded_path(self, name: str) -> Path:
        """The checkpoint directory of the shipped policy `name` (one of `embedded_names()`)."""
        return self.embedded_dir if name == self.embedded else {n: p for n, p in self.embedded_at.values()}[name]

    def embedded_for(self, workstation: str) -> str:
        """The `--model` name of this family's policy trained on `workstation`; refused where none ships."""
        if workstation == "synthetic":
            return self.embedded
        if workstation not in self.embedded_at:
            raise BadInputError(f"rMuscle ships no {self.label} policy trained on {workstation}; pass --model CKPT, "
                                f"one trained there (examples/train_embedded.py --workstation {workstation})")
        return self.embedded_at[workstation][0]

    # -- recognition and loading (torch-free until a model loads) -----------------------------------
    def check_files(self, path: Path, conf: dict, config: str | None, lerobot_version: str | None) -> None:
        """Refuse, in one line naming the fix, a checkpoint directory of this family that cannot load."""

    def owns(self, model) -> bool:
        """Whether `model` is this family's model class."""
        raise NotImplementedError

    def load_bundle(self, path: Path, config: str | None, tokenizer, lerobot_version: str | None):
        """A checkpoint directory of this family → runtime.policy.Bundle."""
        raise NotImplementedError

    def config(self, name_or_config):
        """A named config (or a config) of this family."""
        raise NotImplementedError

    def config_from_dict(self, d: dict):
        raise NotImplementedError

    def config_names(self) -> list[str]:
        """The names `--config` takes for this family."""
        raise NotImplementedError

    def runner(self, bundle):
        """The bundle's runtime.runner.Runner."""
        raise NotImplementedError

    # -- packs ---------------------------------------------------------------------------------------
    def check_pack_sizes(self, url: str, attrs: dict, cfg) -> None:
        """Refuse (runtime.pack.PackError) a pack whose `sizes` disagree with its model config."""

    def pack_compact(self, pack, i: int, entry: dict):
        """Entry i's stored inputs as the family's compact reference inputs (raises PackCorrupt when damaged)."""
        raise NotImplementedError

    def pack_masks(self, pack, i: int):
        """Entry i's stored neuron masks; a family whose reconstruction rebuilds them stores none."""
        from runtime.pack import PackError

        raise PackError(f"{pack.pack_id} is an {self.name} pack: its masks are rebuilt on reconstruction")

    def read_entry(self, pack, i: int):
        """Entry i's stored inputs, as `rebuild_entry` takes them (raises on a damaged chunk or value)."""
        raise NotImplementedError

    def rebuild_entry(self, model, stored, rho_n: float, i: int):
        """Stored inputs → a full reference entry for `model` at ρn."""
        raise NotImplementedError

    def reconstruct(self, pack, model, i: int):
        """Entry i expanded into a full reference entry for `model`, at the pack's ρn."""
        return self.rebuild_entry(model, self.read_entry(pack, i), float(pack.attrs["rho_n"]), i)

    def entry_nbytes(self, pack, bytes_per_value: int) -> int:
        raise NotImplementedError

    def range_problems(self, pack, get) -> list[str]:
        """Values of this family's columns outside what its model accepts (`get(name)` reads a column)."""
        return []

    # -- training and tools ----------------------------------------------------------------------------
    def training_loss(self, model, demos, normalizer, tokenizer, generator, cameras):
        """builders.train's loss: a function of a batch of demo indices → scalar loss."""
        raise NotImplementedError

    def new_model(self, config, seed: int = 0):
        """A seeded random model of a named config (or a config)."""
        raise NotImplementedError

    def fitted_config(self, config: str, cameras: tuple[str, ...], state_dim: int, action_dim: int,
                      image_size: int | None):
        """A named config's sizes fitted to a robot: its cameras, state and action sizes, image side."""
        raise NotImplementedError

    def new_checkpoint(self, out: Path, config: str, cameras: tuple[str, ...], state_dim: int, action_dim: int,
                       image_size: int | None, seed: int, stats: dict):
        """`rmuscle new-checkpoint`: a random model fitted to the robot, exported to `out` → (model, image size)."""
        raise NotImplementedError

    def export(self, model, out: Path, *, action_dim: int, state_dim: int, cameras: tuple[str, ...],
               normalizer_stats: dict) -> None:
        """Write `model` as a LeRobot checkpoint directory of this family, with its shipped tokenizer."""
        raise NotImplementedError

    def random_bundle(self, config: str, cameras: tuple[str, ...], state_dim: int):
        """A bundle of random weights at `config` (benchmarks: speed only)."""
        raise NotImplementedError

    def image_size(self, cfg) -> int:
        raise NotImplementedError

    def shipped_tokenizer(self):
        """The tokenizer at `tokenizer`, loaded."""
        raise NotImplementedError


def names() -> tuple[str, ...]:
    return tuple(REGISTRY)


def _known() -> str:
    """"'pi05' or 'xvla' or 'groot' (π0.5, X-VLA, GR00T N1.6)": the registered names, then how people read them."""
    fams = [family_named(n) for n in REGISTRY]
    return f"{' or '.join(repr(f.name) for f in fams)} ({', '.join(f.label for f in fams)})"


def family_named(name: str) -> Family:
    """The family registered as `name`; anything else is refused listing the known ones."""
    if name not in REGISTRY:
        raise BadInputError(f"model family {name!r} is not one rMuscle runs, not {_known()}")
    return importlib.import_module(REGISTRY[name]).FAMILY


def family_of_config(conf: dict, where: Any) -> Family:
    """The family a LeRobot `config.json` (read from `where`) describes, by its `type`; refused when unknown."""
    kind = conf.get("type")
    if kind in REGISTRY:
        return family_named(kind)
    if kind is None and conf.get("model_type") is not None:
        for name in REGISTRY:
            if conf["model_type"] in family_named(name).model_types:
                return family_named(name)
        kind = conf["model_type"]
    raise CheckpointError(f"{where} describes a {kind!r} policy, not {_known()}; pass a checkpoint of a family "
                          "rMuscle runs")


def family_of_model(model) -> Family:
    """The family whose model class `model` is; a model of none is refused (never taken for another)."""
    for name in REGISTRY:
        fam = family_named(name)
        if fam.owns(model):
            return fam
    raise BadInputError(f"a {type(model).__name__} is no model of a family rMuscle runs, not {_known()}")


def family_of_embedded(source: str) -> Family | None:
    """The family whose embedded policy `source` names, or None."""
    return next((f for f in map(family_named, REGISTRY) if str(source) in f.embedded_names()), None)


def family_of_config_name(name: str) -> Family:
    """The family that names a config `name` ("bench": π0.5's, "xvla_bench": X-VLA's); "tiny", which every family
    accepts, is the first registered family's. An unknown name is refused listing every family's."""
    fams = [family_named(n) for n in REGISTRY]
    for fam in fams:
        if name in fam.config_names():
            return fam
    listed = "; ".join(f"{f.label}: {', '.join(f.config_names())}" for f in fams)
    raise BadInputError(f"--config {name!r} names no model config ({listed})")


def runner_for(bundle):
    """The bundle's runner (runtime.runner.Runner), from its family."""
    return bundle.family_spec.runner(bundle)
