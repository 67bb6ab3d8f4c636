"""X-VLA declared as a family (runtime/family.py): LeRobot's `xvla` checkpoints, packs of Florence-2's context with
proprio and domain (a replay of the reference's loop rebuilds x̄, the context rows' keys and values and the masks),
both caches inside the denoising loop.

Torch-free at import: each method imports what it runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from runtime.family import Family
from runtime.pack_schema import COMMON_COLUMNS, DOMAIN, FEATURES, PROPRIO
from runtime.sources import EMBEDDED_XVLA

ASSETS = Path(__file__).resolve().parents[1] / "assets"
# BART's layout, trained on the workstation's instructions (builders/xvla_tokenizer.py)
XVLA_TOKENIZER = ASSETS / "xvla_tokenizer" / "tokenizer.json"


class XVLAFamily(Family):
    name = "xvla"
    label = "X-VLA"
    embedded = EMBEDDED_XVLA
    embedded_dir = ASSETS / "embedded_xvla"
    tokenizer = XVLA_TOKENIZER
    tiny_config = "xvla_tiny"
    bench_config = "xvla_bench"
    embedded_config = "xvla_embedded"
    nirvana_prefix = 4  # NIRVANA's reused denoise steps for X-VLA (paper §6.1)
    skips_steps = True  # its entries are dense replays: each step's prediction is recorded (step_change)
    takes_config = False  # its config.json records every size
    # Florence-2's context (encoder rows, then the other views' image rows), proprio and domain
    pack_schema = {
        FEATURES: ("float16", ("N", "context_rows", "projection_dim")),
        PROPRIO: ("float32", ("N", "proprio_dim")),
        DOMAIN: ("int32", ("N",)),
        **COMMON_COLUMNS,
    }
    pack_sizes = ("cameras", "context_rows", "vlm_rows", "projection_dim", "proprio_dim", "state_dim", "history_len",
                  "depth", "groups")
    pack_attrs = ("model_family",)
    # X-VLA's steps cost more (Florence-2 runs per view): fewer steps on fewer episodes at a lower rate, one DAgger
    # round driven by the dense policy (timings: BENCHMARKS.md, "e2e, X-VLA")
    embedded_recipe = {"minutes": 24.0, "episodes": 300, "lr": 3e-3, "dagger_rounds": 1, "dagger_steps": 1500,
                       "dagger_lr": 1e-3, "dagger_policy": ["vanilla"]}

    # -- recognition and loading -----------------------------------------------------------------------
    def check_files(self, path, conf, config, lerobot_version) -> None:
        # what X-VLA runs does not depend on the LeRobot version; its key layout tells the rest at load
        from runtime.errors import BadInputError

        if config is not None:
            raise BadInputError(f"{path} is an X-VLA checkpoint: its config.json records every size; drop --config")

    def owns(self, model) -> bool:
        from runtime.xvla.model import XVLA

        return isinstance(model, XVLA)

    def load_bundle(self, path, config, tokenizer, lerobot_version):
        from runtime.xvla.checkpoint import xvla_bundle

        return xvla_bundle(Path(path), tokenizer, lerobot_version)

    def config(self, name_or_config):
        from runtime.xvla.config import xvla_config

        return xvla_config(name_or_config)

    def config_from_dict(self, d: dict):
        from runtime.xvla.config import XVLAConfig

        return XVLAConfig.from_dict(d)

    def config_names(self) -> list[str]:
        from runtime.xvla.config import XVLA_CONFIGS

        return ["tiny", *sorted(XVLA_CONFIGS)]

    def runner(self, bundle):
        from runtime.xvla.runner import XVLARunner

        return XVLARunner(bundle)

    def image_size(self, cfg) -> int:
        return cfg.image_size

    def shipped_tokenizer(self):
        from runtime.xvla.preprocess import load_bart_tokenizer

        return load_bart_tokenizer(self.tokenizer)

    # -- packs -------------------------------------------------------------------------------------------
    def check_pack_sizes(self, url, attrs, cfg) -> None:
        from runtime.pack import PackError

        sizes = attrs["sizes"]
        agree = {"cameras": len(attrs["cameras"]), "groups": len(attrs["groups"]), "depth": cfg.depth,
                 "projection_dim": cfg.projection_dim, "proprio_dim": cfg.dim_proprio}
        # the encoder's rows are the main view's image tokens and the padded prompt; each other view adds its tokens
        per_view = sizes["vlm_rows"] - cfg.tokenizer_max_length
        if per_view < 1 or sizes["context_rows"] != sizes["vlm_rows"] + (len(attrs["cameras"]) - 1) * per_view:
            raise PackError(f"{url}: sizes.vlm_rows {sizes['vlm_rows']} and context_rows {sizes['context_rows']} do not "
                            f"fit {len(attrs['cameras'])} views and a {cfg.tokenizer_max_length}-token prompt; "
                            "rebuild it with `rmuscle build-pack`")
        for key, want in agree.items():
            if sizes[key] != want:
                raise PackError(f"{url}: sizes.{key} is {sizes[key]}, its model config and attributes say {want}; "
                                "rebuild it with `rmuscle build-pack`")

    def pack_compact(self, pack, i: int, entry: dict):
        import torch

        from runtime.pack import PackCorrupt
        from runtime.xvla.caches import XVLACompact, reference_noise

        cfg, vlm_rows = pack.model_config, int(pack.attrs["sizes"]["vlm_rows"])
        if not np.all(np.isfinite(entry["features"])) or not np.all(np.isfinite(entry["proprio"])):
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s context or proprio holds NaN or inf")
        if not 0 <= int(entry["domain"]) < cfg.num_domains:
            raise PackCorrupt(f"{pack.pack_id}: entry {i}'s domain {int(entry['domain'])} lies outside "
                              f"0..{cfg.num_domains - 1}")
        ctx = torch.from_numpy(entry["features"].astype(np.float32))
        return XVLACompact(ctx[:vlm_rows], ctx[vlm_rows:], torch.from_numpy(entry["proprio"]), int(entry["domain"]),
                           reference_noise(cfg, int(entry["noise_seed"])))

    def read_entry(self, pack, i: int):
        return pack.compact_inputs(i)

    def rebuild_entry(self, model, stored, rho_n: float, i: int):
        """A dense replay of the reference's loop: x̄, the context rows' keys and values and the masks at ρn."""
        from runtime.xvla.caches import reconstruct_xvla_entry

        return reconstruct_xvla_entry(model, stored, rho_n)

    def entry_nbytes(self, pack, bytes_per_value: int) -> int:
        from runtime.xvla.config import xvla_entry_nbytes

        return xvla_entry_nbytes(pack.model_config, int(pack.attrs["sizes"]["context_rows"]), bytes_per_value,
                                 pack.ratios[1], len(pack.attrs["groups"]))

    def range_problems(self, pack, get) -> list[str]:
        problems = []
        d, n_dom = get(DOMAIN), pack.model_config.num_domains
        if d.size and (d.min() < 0 or d.max() >= n_dom):
            problems.append(f"{DOMAIN}: domain ids outside 0..{n_dom - 1} ({d.min()}..{d.max()})")
        if not np.all(np.isfinite(get(PROPRIO))):
            problems.append(f"{PROPRIO}: holds NaN or inf")
        return problems

    # -- training and tools ------------------------------------------------------------------------------
    def training_loss(self, model, demos, normalizer, tokenizer, generator, cameras):
        from runtime.xvla.training import flow_loss

        return flow_loss(model, demos, normalizer, tokenizer, generator, cameras)

    def new_model(self, config, seed: int = 0):
        from runtime.xvla.model import XVLA

        return XVLA.from_config(config, seed=seed)

    def fitted_config(self, config, cameras, state_dim, action_dim, image_size):
        from runtime.xvla.config import xvla_config

        cfg = xvla_config("xvla_tiny" if config == "tiny" else config)
        return cfg.replace(action_mode="auto", action_dim=action_dim, max_action_dim=max(cfg.max_action_dim, action_dim),
                           max_state_dim=max(cfg.max_state_dim, state_dim), num_image_views=len(cameras),
                           image_size=image_size or cfg.image_size)

    def new_checkpoint(self, out, config, cameras, state_dim, action_dim, image_size, seed, stats):
        """A random model at `config`'s sizes fitted to the robot, exported to `out` → (model, image size)."""
        from runtime.xvla.checkpoint import export_xvla_checkpoint
        from runtime.xvla.model import XVLA

        cfg = self.fitted_config(config, cameras, state_dim, action_dim, image_size)
        model = XVLA.from_config(cfg, seed=seed)
        export_xvla_checkpoint(model, out, state_dim=state_dim, cameras=cameras, normalizer_stats=stats)
        return model, cfg.image_size

    def export(self, model, out, *, action_dim, state_dim, cameras, normalizer_stats) -> None:
        """LeRobot's XVLAPolicy layout and the shipped BART-layout tokenizer of the workstation's instructions."""
        import shutil

        from runtime.xvla.checkpoint import export_xvla_checkpoint

        export_xvla_checkpoint(model, out, state_dim=state_dim, cameras=cameras, normalizer_stats=normalizer_stats)
        shutil.copy(self.tokenizer, Path(out) / "tokenizer.json")

    def random_bundle(self, config: str, cameras: tuple[str, ...], state_dim: int):
        """A bundle of random weights at `config` (benchmarks: speed only)."""
        from runtime.observation import ObservationSpec
        from runtime.policy import Bundle
        from runtime.preprocess import Normalizer
        from runtime.xvla.config import xvla_config
        from runtime.xvla.model import XVLA
        from runtime.xvla.preprocess import load_bart_tokenizer

        cfg = xvla_config(config).replace(num_image_views=len(cameras))
        return Bundle(XVLA.from_config(cfg, seed=0), load_bart_tokenizer(self.tokenizer), Normalizer.identity(),
                      ObservationSpec(cameras, cfg.image_size, state_dim), state_dim, source=f"{config} (random weights)")


FAMILY = XVLAFamily()
