"""π0.5 declared as a family (runtime/family.py): LeRobot's `pi05` checkpoints, SigLIP-feature packs with ranked
masks, the Context Cache in the VLM prefill and the Action Cache in the expert's denoise.

Torch-free at import: each method imports what it runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.family import Family
from runtime.pack_schema import COMMON_COLUMNS, FEATURES, IMG_MASKS, MASKS, TOKEN_MASK, TOKENS
from runtime.sources import EMBEDDED, EMBEDDED_METAWORLD

ASSETS = Path(__file__).resolve().parents[1] / "assets"
TINY_TOKENIZER = ASSETS / "tiny_tokenizer.json"  # the shipped vocabulary of the tiny configs


class Pi05Family(Family):
    name = "pi05"
    label = "π0.5"
    embedded = EMBEDDED
    embedded_dir = ASSETS / "embedded"
    embedded_at = {"metaworld": (EMBEDDED_METAWORLD, ASSETS / "embedded_metaworld")}  # one network for MT10
    tokenizer = TINY_TOKENIZER
    tiny_config = "tiny"
    bench_config = "bench"
    embedded_config = "tiny"
    nirvana_prefix = 5  # NIRVANA's reused denoise steps (paper §6.1)
    takes_config = True
    # SigLIP features at the retrieval layer + prompt tokens (a prefill rebuilds x̄, ȳ), ranked masks
    pack_schema = {
        FEATURES: ("float16", ("N", "cameras", "tokens_per_image", "vision_width")),
        IMG_MASKS: ("bool", ("N", "cameras")),
        TOKENS: ("int32", ("N", "prompt_len")),
        TOKEN_MASK: ("bool", ("N", "prompt_len")),
        **COMMON_COLUMNS,
        MASKS: ("int32", ("N", "expert_layers", "groups", "mask_k")),
    }
    pack_sizes = ("cameras", "tokens_per_image", "vision_width", "prompt_len", "state_dim", "history_len",
                  "expert_layers", "groups", "mask_k")
    pack_attrs = ("feature_layer",)
    # what examples/train_embedded.py trains the shipped weights with (its defaults)
    embedded_recipe = {"minutes": 25.0, "episodes": 400, "lr": 8e-3, "dagger_rounds": 2, "dagger_steps": 3500,
                       "dagger_lr": 2e-3, "dagger_policy": ["vanilla", "rmuscle_default"]}

    # -- recognition and loading -----------------------------------------------------------------------
    def check_files(self, path, conf, config, lerobot_version) -> None:
        from runtime.lerobot_format import decide, detect_version, safetensors_header
        from runtime.sources import WEIGHTS_FILE

        keys, metadata = safetensors_header(path / WEIGHTS_FILE)
        decide(path, detect_version(path, conf, keys, metadata), lerobot_version)  # the header's answer, or a refusal

    def owns(self, model) -> bool:
        from runtime.pi05.model import Pi05

        return isinstance(model, Pi05)

    def load_bundle(self, path, config, tokenizer, lerobot_version):
        from runtime.pi05.checkpoint import checkpoint_bundle

        return checkpoint_bundle(Path(path), config, tokenizer, lerobot_version)

    def config(self, name_or_config):
        from runtime.pi05.config import resolve

        return resolve(name_or_config)

    def config_from_dict(self, d: dict):
        from runtime.pi05.config import Pi05Config

        return Pi05Config.from_dict(d)

    def config_names(self) -> list[str]:
        from runtime.pi05.config import CONFIGS

        return sorted(CONFIGS)

    def runner(self, bundle):
        from runtime.pi05.runner import Pi05Runner

        return Pi05Runner(bundle)

    def image_size(self, cfg) -> int:
        return cfg.vision.image_size

    def shipped_tokenizer(self):
        from runtime.pi05.preprocess import load_tokenizer

        return load_tokenizer(self.tokenizer)

    # -- packs -------------------------------------------------------------------------------------------
    def check_pack_sizes(self, url, attrs, cfg) -> None:
        from runtime.pack import PackError

        sizes = attrs["sizes"]
        agree = {"cameras": len(attrs["cameras"]), "groups": len(attrs["groups"]), "expert_layers": cfg.expert.depth,
                 "vision_width": cfg.vision.width, "prompt_len": cfg.tokenizer_max_length}
        for key, want in agree.items():
            if sizes[key] != want:
                raise PackError(f"{url}: sizes.{key} is {sizes[key]}, its model config and attributes say {want}; "
                                "rebuild it with `rmuscle build-pack`")
        if sizes["mask_k"] > cfg.expert.mlp_dim:
            raise PackError(f"{url}: sizes.mask_k {sizes['mask_k']} exceeds the expert's {cfg.expert.mlp_dim} neurons")

    def pack_compact(self, pack, i: int, entry: dict):
        import torch

        from runtime.pack import PackCorrupt
        from runtime.pi05.caches import CompactInputs

        vocab = pack.model_config.vocab_size
        if not np.all(np.isfinite(entry["features"])):
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s features hold NaN or inf")
        if entry["tokens"].size and (entry["tokens"].min() < 0 or entry["tokens"].max() >= vocab):
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s prompt tokens lie outside the vocabulary 0..{vocab - 1}")
        return CompactInputs(torch.from_numpy(entry["features"].astype(np.float32)), torch.from_numpy(entry["img_masks"]),
                             torch.from_numpy(entry["tokens"].astype(np.int64)), torch.from_numpy(entry["token_mask"]))

    def pack_masks(self, pack, i: int):
        import torch

        from runtime.pack import PackCorrupt

        idx = pack.group[MASKS][i]  # [layers, groups, K]
        width = pack.model_config.expert.mlp_dim
        if idx.size and (idx.min() < 0 or idx.max() >= width):
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s masks hold neuron indices outside 0..{width - 1}")
        return [[torch.from_numpy(g.astype(np.int64)) for g in layer] for layer in idx]

    def read_entry(self, pack, i: int):
        return pack.compact_inputs(i), pack.masks(i)

    def rebuild_entry(self, model, stored, rho_n: float, i: int):
        """A dense prefill on the compact inputs; the stored masks at ρn."""
        from runtime.pi05.caches import reconstruct_entry

        compact, masks = stored
        return reconstruct_entry(model, compact, masks, rho_n, entry_id=i)

    def entry_nbytes(self, pack, bytes_per_value: int) -> int:
        from runtime.pi05.config import entry_nbytes

        return entry_nbytes(pack.model_config, bytes_per_value, pack.ratios[1])

    def range_problems(self, pack, get) -> list[str]:
        problems = []
        width, vocab = pack.model_config.expert.mlp_dim, pack.model_config.vocab_size
        m, t = get(MASKS), get(TOKENS)
        if m.size and (m.min() < 0 or m.max() >= width):
            problems.append(f"{MASKS}: neuron indices outside 0..{width - 1} ({m.min()}..{m.max()})")
        elif m.size and (np.diff(np.sort(m, axis=-1), axis=-1) == 0).any():
            problems.append(f"{MASKS}: a mask names a neuron twice (a ranked mask holds each once)")
        if t.size and (t.min() < 0 or t.max() >= vocab):
            problems.append(f"{TOKENS}: token ids outside 0..{vocab - 1}")
        return problems

    # -- training and tools ------------------------------------------------------------------------------
    def training_loss(self, model, demos, normalizer, tokenizer, generator, cameras):
        from runtime.pi05.training import flow_loss

        return flow_loss(model, demos, normalizer, tokenizer, generator, cameras)

    def new_model(self, config, seed: int = 0):
        from runtime.pi05.model import Pi05

        return Pi05.from_config(config, seed=seed)

    def fitted_config(self, config, cameras, state_dim, action_dim, image_size):
        import dataclasses

        from runtime.errors import BadInputError
        from runtime.pi05.config import from_name

        cfg = from_name(config)
        if image_size is not None:
            if image_size % cfg.vision.patch_size:
                raise BadInputError(f"--image-size {image_size}: π0.5's SigLIP needs a multiple of its patch, "
                                    f"{cfg.vision.patch_size}")
            cfg = cfg.replace(vision=dataclasses.replace(cfg.vision, image_size=image_size))
        return cfg.replace(num_cameras=len(cameras), max_state_dim=max(cfg.max_state_dim, state_dim),
                           max_action_dim=max(cfg.max_action_dim, action_dim))

    def new_checkpoint(self, out, config, cameras, state_dim, action_dim, image_size, seed, stats):
        """A random model at `config`'s sizes fitted to the robot, exported to `out` → (model, image size)."""
        from runtime.pi05.checkpoint import export_checkpoint
        from runtime.pi05.model import Pi05

        cfg = self.fitted_config(config, cameras, state_dim, action_dim, image_size)
        model = Pi05.from_config(cfg, seed=seed)
        export_checkpoint(model, out, action_dim=action_dim, state_dim=state_dim, cameras=cameras, normalizer_stats=stats)
        return model, cfg.vision.image_size

    def export(self, model, out, *, action_dim, state_dim, cameras, normalizer_stats) -> None:
        """LeRobot's pi05 layout, our sizes beside it, and the shipped tokenizer."""
        from runtime.pi05.checkpoint import export_checkpoint

        export_checkpoint(model, out, action_dim=action_dim, state_dim=state_dim, cameras=cameras,
                          normalizer_stats=normalizer_stats, tokenizer=self.tokenizer)

    def random_bundle(self, config: str, cameras: tuple[str, ...], state_dim: int):
        """A bundle of random weights at `config` (benchmarks: speed only)."""
        from runtime.pi05.config import from_name
        from runtime.pi05.model import Pi05
        from runtime.pi05.preprocess import load_tokenizer, observation_spec
        from runtime.policy import Bundle
        from runtime.preprocess import Normalizer

        cfg = from_name(config)
        return Bundle(Pi05.from_config(cfg, seed=0), load_tokenizer(None), Normalizer.identity(),
                      observation_spec(cfg, state_dim, cameras), state_dim, source=f"{config} (random weights)")


FAMILY = Pi05Family()
