"""GR00T N1.6 declared as a family (runtime/family.py): Isaac-GR00T's `Gr00tN1d6` checkpoints (config.json's
`model_type`), packs of the image tokens after Eagle's connector with the prompt's token ids, the normalised state
and the embodiment (a replay of the reference call rebuilds the Context Cache's image rows per Qwen3 layer and the
Action Cache's masks over the DiT), the Context Cache in the Qwen3 prefill and the Action Cache in the DiT.

Torch-free at import: each method imports what it runs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from runtime.family import Family
from runtime.pack_schema import COMMON_COLUMNS, EMBODIMENT, FEATURES, PROPRIO, TOKEN_MASK, TOKENS
from runtime.sources import EMBEDDED_GROOT

ASSETS = Path(__file__).resolve().parents[1] / "assets"
# Eagle's layout (special tokens, chat template) on a small vocabulary: builders/groot_tokenizer.py
GROOT_TOKENIZER = ASSETS / "groot_tokenizer"
TEXT_ROWS = 192  # prompt tokens a pack entry holds beyond its image placeholders (the template and the instruction)
EMBODIMENT_TAG = "new_embodiment"  # Isaac-GR00T's tag for a robot it was not pre-trained on


class GrootFamily(Family):
    name = "groot"
    label = "GR00T N1.6"
    embedded = EMBEDDED_GROOT
    embedded_dir = ASSETS / "embedded_groot"
    tokenizer = GROOT_TOKENIZER / "tokenizer.json"
    tiny_config = "groot_tiny"
    bench_config = "groot_bench"
    embedded_config = "groot_embedded"
    model_types = ("Gr00tN1d6", "gr00t_n1d6")  # what Isaac-GR00T's config.json says under `model_type`
    weights_files = ("model.safetensors", "model.safetensors.index.json")  # one file, or Isaac-GR00T's shards
    nirvana_prefix = 1  # the paper profiles NIRVANA's reused prefix to one step of GR00T's four (§6.1)
    takes_config = False  # its config.json and weights record every size
    pack_schema = {
        FEATURES: ("float16", ("N", "image_rows", "backbone_dim")),
        TOKENS: ("int32", ("N", "prompt_len")),
        TOKEN_MASK: ("bool", ("N", "prompt_len")),
        PROPRIO: ("float32", ("N", "max_state_dim")),
        EMBODIMENT: ("int32", ("N",)),
        **COMMON_COLUMNS,
    }
    pack_sizes = ("cameras", "image_rows", "backbone_dim", "prompt_len", "max_state_dim", "state_dim", "history_len",
                  "llm_layers", "blocks", "groups")
    pack_attrs = ("model_family", "embodiment")
    # π0.5's recipe (400 demonstrations per family, 12,000 steps) with one DAgger round driven by the dense policy;
    # the shipped weights: `--family groot --stop-after 12000` (53 min here beside other work; training.json)
    embedded_recipe = {"minutes": 40.0, "episodes": 400, "lr": 5e-3, "dagger_rounds": 1, "dagger_steps": 3000,
                       "dagger_lr": 1e-3, "dagger_policy": ["vanilla"]}

    # -- recognition and loading -----------------------------------------------------------------------
    def check_files(self, path, conf, config, lerobot_version) -> None:
        from runtime.errors import BadInputError

        if config is not None:
            raise BadInputError(f"{path} is a GR00T N1.6 checkpoint: its config.json and weights record every size; "
                                "drop --config")
        if lerobot_version is not None:
            raise BadInputError(f"{path} is an Isaac-GR00T checkpoint, not LeRobot's; drop --lerobot-version")

    def owns(self, model) -> bool:
        from runtime.groot.model import GrootN16

        return isinstance(model, GrootN16)

    def load_bundle(self, path, config, tokenizer, lerobot_version):
        from runtime.groot.checkpoint import load_checkpoint
        from runtime.groot.preprocess import GrootPreprocessor

        path = Path(path)
        eagle = None if tokenizer is None else (Path(tokenizer) if Path(tokenizer).is_dir() else Path(tokenizer).parent)
        pre = GrootPreprocessor.from_dir(path, eagle)
        tag = sole_embodiment(pre.processor, path)
        return self._bundle(load_checkpoint(path, pre.image_token_id, eagle), pre, tag, str(path))

    def _bundle(self, model, pre, tag: str, source: str):
        """The bundle of `model` serving embodiment `tag` of its processor: its cameras, sizes and horizon."""
        from runtime.observation import ObservationSpec
        from runtime.policy import Bundle
        from runtime.preprocess import Normalizer

        emb = pre.processor.embodiment(tag)
        spec = ObservationSpec(tuple(emb.video), self.image_size(model.cfg, pre), emb.state_dim)
        return Bundle(model, pre, Normalizer.identity(), spec, emb.action_dim, source=source,
                      meta={"embodiment": tag, "embodiment_id": emb.index,
                            "serve_metadata": {"embodiment": {"tag": tag, "id": emb.index}}},
                      n_action_steps=emb.horizon)

    def config(self, name_or_config):
        from runtime.groot.config import groot_config

        return groot_config(name_or_config)

    def config_from_dict(self, d: dict):
        from runtime.groot.config import GrootConfig

        return GrootConfig.from_dict(d)

    def config_names(self) -> list[str]:
        from runtime.groot.config import GROOT_CONFIGS

        return ["tiny", *sorted(GROOT_CONFIGS)]

    def runner(self, bundle):
        from runtime.groot.runner import GrootRunner

        return GrootRunner(bundle)

    def image_size(self, cfg, pre=None) -> int:
        """The side frames are scaled to: the processor's shortest edge when a checkpoint's files give it, else the
        vision tower's native side (patch × position grid: 224 for SigLIP2)."""
        kw = pre.processor.kwargs if pre is not None else {}
        edge = kw.get("shortest_image_edge") or (kw.get("image_target_size") or [None])[0]
        return int(edge) if edge else cfg.patch_size * cfg.vit_grid

    def shipped_tokenizer(self):
        from tokenizers import Tokenizer

        return Tokenizer.from_file(str(self.tokenizer))

    # -- packs -------------------------------------------------------------------------------------------
    def check_pack_sizes(self, url, attrs, cfg) -> None:
        from runtime.pack import PackError

        sizes = attrs["sizes"]
        agree = {"backbone_dim": cfg.backbone_embedding_dim, "max_state_dim": cfg.max_state_dim,
                 "llm_layers": cfg.llm_layers, "blocks": cfg.num_layers, "groups": len(attrs["groups"]),
                 "cameras": len(attrs["cameras"])}
        for key, want in agree.items():
            if sizes[key] != want:
                raise PackError(f"{url}: sizes.{key} is {sizes[key]}, its model config and attributes say {want}; "
                                "rebuild it with `rmuscle build-pack`")
        if sizes["prompt_len"] < sizes["image_rows"]:
            raise PackError(f"{url}: sizes.prompt_len {sizes['prompt_len']} cannot hold {sizes['image_rows']} image "
                            "rows; rebuild it with `rmuscle build-pack`")

    def pack_compact(self, pack, i: int, entry: dict):
        import torch

        from runtime.groot.caches import GrootCompact, reference_noise
        from runtime.pack import PackCorrupt

        cfg = pack.model_config
        if not np.all(np.isfinite(entry["features"])) or not np.all(np.isfinite(entry["proprio"])):
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s image rows or state holds NaN or inf")
        emb = int(entry["embodiment"])
        if not 0 <= emb < cfg.max_num_embodiments:
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s embodiment {emb} lies outside 0..{cfg.max_num_embodiments - 1}")
        ids = entry["tokens"][entry["token_mask"]].astype(np.int64)
        if ids.size and (ids.min() < 0 or ids.max() >= cfg.vocab_size):
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s token ids lie outside the vocabulary of {cfg.vocab_size}")
        return GrootCompact(torch.from_numpy(entry["features"].astype(np.float32)), torch.from_numpy(ids),
                            torch.from_numpy(entry["proprio"].astype(np.float32)), emb,
                            reference_noise(cfg, int(entry["noise_seed"])))

    def read_entry(self, pack, i: int):
        return pack.compact_inputs(i)

    def rebuild_entry(self, model, stored, rho_n: float, i: int):
        """A dense replay of the reference call: its image rows per Qwen3 layer and its masks at ρn."""
        import torch

        from runtime.groot.caches import CachedGroot, call_from_compact, reconstruct_groot_entry

        with torch.inference_mode():  # the wrappers install once; a second CachedGroot finds them in place
            return reconstruct_groot_entry(CachedGroot(model), call_from_compact(model, stored),
                                           stored.noise[None].to(model.dtype), rho_n)

    def entry_nbytes(self, pack, bytes_per_value: int) -> int:
        cfg, sizes = pack.model_config, pack.attrs["sizes"]
        k = math.ceil(pack.ratios[1] * cfg.mlp_dim)
        context = 2 * cfg.llm_layers * int(sizes["image_rows"]) * cfg.backbone_embedding_dim * bytes_per_value
        return context + cfg.num_layers * len(pack.attrs["groups"]) * k * 8

    def range_problems(self, pack, get) -> list[str]:
        problems = []
        e, n = get(EMBODIMENT), pack.model_config.max_num_embodiments
        if e.size and (e.min() < 0 or e.max() >= n):
            problems.append(f"{EMBODIMENT}: embodiment ids outside 0..{n - 1} ({e.min()}..{e.max()})")
        if not np.all(np.isfinite(get(PROPRIO))):
            problems.append(f"{PROPRIO}: holds NaN or inf")
        return problems

    # -- training and tools ------------------------------------------------------------------------------
    def training_loss(self, model, demos, normalizer, tokenizer, generator, cameras):
        """`tokenizer` is a checkpoint's GrootPreprocessor (`--learn`), or the shipped tokenizer for a model trained
        in memory: then the processor is the one `export` will write, from `normalizer`'s statistics."""
        from runtime.groot.preprocess import GrootPreprocessor
        from runtime.groot.training import flow_loss

        pre = tokenizer if isinstance(tokenizer, GrootPreprocessor) else self.preprocessor(model.cfg, normalizer.stats,
                                                                                             cameras)
        return flow_loss(model, demos, pre, generator, cameras)

    def preprocessor(self, cfg, stats: dict, cameras, image_size: int | None = None):
        """The GrootPreprocessor `export` gives a model at `cfg` with these statistics (written aside, read back)."""
        import tempfile

        from runtime.groot.checkpoint import write_processor_files
        from runtime.groot.preprocess import GrootPreprocessor

        with tempfile.TemporaryDirectory(prefix="rmuscle-groot-processor-") as tmp:
            write_processor_files(tmp, cfg, cameras=cameras, stats=stats, image_size=image_size or self.image_size(cfg),
                                  tokenizer_dir=GROOT_TOKENIZER, tag=EMBODIMENT_TAG)
            return GrootPreprocessor.from_dir(tmp)

    def new_model(self, config, seed: int = 0):
        """A seeded random model; its image placeholder is the shipped tokenizer's <IMG_CONTEXT>."""
        from runtime.groot.config import groot_config
        from runtime.groot.model import GrootN16

        cfg = groot_config(config)
        token = self.shipped_tokenizer().token_to_id("<IMG_CONTEXT>")
        return GrootN16.from_config(cfg, seed=seed, image_token_index=token if token < cfg.vocab_size else None)

    def fitted_config(self, config, cameras, state_dim, action_dim, image_size):
        """A named config fitted to a robot; the tiny one takes SigLIP2's patch 14 (Eagle's 28-pixel rule) and the
        shipped tokenizer's vocabulary."""
        from runtime.errors import BadInputError
        from runtime.groot.config import groot_config

        cfg = groot_config("groot_tiny" if config == "tiny" else config)
        if cfg.name == "groot_tiny":
            cfg = cfg.replace(patch_size=14, vit_grid=8, vocab_size=self.shipped_tokenizer().get_vocab_size())
        if state_dim > cfg.max_state_dim or action_dim > cfg.max_action_dim:
            cfg = cfg.replace(max_state_dim=max(cfg.max_state_dim, state_dim),
                              max_action_dim=max(cfg.max_action_dim, action_dim))
        if image_size is not None and image_size < 28:
            raise BadInputError(f"--image-size {image_size}: GR00T's processor needs frames of at least 28 pixels")
        return cfg

    def new_checkpoint(self, out, config, cameras, state_dim, action_dim, image_size, seed, stats):
        """A random model at `config`'s sizes fitted to the robot, exported to `out` → (model, image size)."""
        cfg = self.fitted_config(config, cameras, state_dim, action_dim, image_size)
        model = self.new_model(cfg, seed)
        size = image_size or self.image_size(cfg)
        self.export(model, out, action_dim=action_dim, state_dim=state_dim, cameras=cameras, normalizer_stats=stats,
                    image_size=size)
        return model, size

    def export(self, model, out, *, action_dim, state_dim, cameras, normalizer_stats, image_size=None) -> None:
        """Isaac-GR00T's layout (config.json, model.safetensors, processor_config.json, statistics.json,
        embodiment_id.json) with the shipped Eagle-layout tokenizer and chat template."""
        from runtime.groot.checkpoint import export_groot_checkpoint

        export_groot_checkpoint(model, Path(out), cameras=cameras, state_dim=state_dim, action_dim=action_dim,
                                stats=normalizer_stats, image_size=image_size or self.image_size(model.cfg),
                                tokenizer_dir=GROOT_TOKENIZER, tag=EMBODIMENT_TAG)

    def random_bundle(self, config: str, cameras: tuple[str, ...], state_dim: int):
        """A bundle of random weights at `config` fitted to the robot, with the processor `export` would write for
        unit statistics (benchmarks: speed only)."""
        cfg = self.fitted_config(config, cameras, state_dim, state_dim, None)
        unit = {"min": np.full(state_dim, -1.0), "max": np.full(state_dim, 1.0), "mean": np.zeros(state_dim),
                "std": np.ones(state_dim), "q01": np.full(state_dim, -1.0), "q99": np.full(state_dim, 1.0)}
        pre = self.preprocessor(cfg, {"observation.state": unit, "action": unit}, cameras)
        return self._bundle(self.new_model(cfg, seed=0), pre, EMBODIMENT_TAG, f"{config} (random weights)")


def sole_embodiment(processor, path) -> str:
    """The embodiment a checkpoint serves: its only one; several are refused naming them (rMuscle serves one robot
    per checkpoint directory)."""
    from runtime.errors import CheckpointError

    tags = sorted(processor.embodiments)
    if len(tags) != 1:
        raise CheckpointError(f"{path} configures {len(tags)} embodiments ({', '.join(tags) or 'none'}); rMuscle serves "
                              "one robot per checkpoint: keep the one your robot is in processor_config.json's "
                              "modality_configs")
    return tags[0]


FAMILY = GrootFamily()
