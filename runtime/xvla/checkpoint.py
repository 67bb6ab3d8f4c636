"""X-VLA checkpoints in LeRobot's XVLAPolicy layout: strict loading (Florence-2's native 0.6.1 keys mapped to the
vendored layout first), export, and the bundle a checkpoint directory gives."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import torch

from runtime.errors import CheckpointError
from runtime.sources import CONFIG_FILE, WEIGHTS_FILE
from runtime.xvla.config import XVLAConfig
from runtime.xvla.model import XVLA


# ----------------------------------------------------------------------------- checkpoints
# LeRobot's Florence-2 ties the BART encoder's token embedding to `shared`; its loader copies one to the other.
_ENCODER_EMBED = "vlm.language_model.model.encoder.embed_tokens.weight"
_SHARED = "vlm.language_model.model.shared.weight"


# LeRobot 0.6.1 saves Florence-2 in transformers' native layout; ours (and LeRobot 0.4 to 0.6.0's) is the vendored
# remote-code one. Native → vendored, the inverse of 0.6.1's `_remap_vendored_florence_state_dict`; first match wins.
_BLOCK = r"vlm\.vision_tower\.blocks\.(\d+)\.(\d+)\."
_NATIVE_TO_VENDORED = [(re.compile(p), r) for p, r in (
    (r"vlm\.vision_tower\.convs\.(\d+)\.conv\.", r"vlm.vision_tower.convs.\1.proj."),
    (_BLOCK + r"(spatial_block|channel_block)\.(conv1|conv2)\.", r"vlm.vision_tower.blocks.\1.\2.\3.\4.fn.dw."),
    (_BLOCK + r"spatial_block\.norm1\.", r"vlm.vision_tower.blocks.\1.\2.spatial_block.window_attn.norm."),
    (_BLOCK + r"channel_block\.norm1\.", r"vlm.vision_tower.blocks.\1.\2.channel_block.channel_attn.norm."),
    (_BLOCK + r"(spatial_block|channel_block)\.(window_attn|channel_attn)\.", r"vlm.vision_tower.blocks.\1.\2.\3.\4.fn."),
    (_BLOCK + r"(spatial_block|channel_block)\.norm2\.", r"vlm.vision_tower.blocks.\1.\2.\3.ffn.norm."),
    (_BLOCK + r"(spatial_block|channel_block)\.ffn\.", r"vlm.vision_tower.blocks.\1.\2.\3.ffn.fn.net."),
    (r"vlm\.multi_modal_projector\.image_proj_norm\.", "vlm.image_proj_norm."),
    (r"vlm\.multi_modal_projector\.image_position_embed\.", "vlm.image_pos_embed."),
    (r"vlm\.multi_modal_projector\.visual_temporal_embed\.", "vlm.visual_temporal_embed."),
    (r"vlm\.language_model\.(?!model\.)", "vlm.language_model.model."),
)]
_NATIVE_PROJECTION = "vlm.multi_modal_projector.image_projection.weight"  # nn.Linear: the vendored parameter, transposed
_LOGITS_BIAS = "vlm.language_model.final_logits_bias"  # vendored only; text generation's, never X-VLA's


def is_native_florence(keys) -> bool:
    """LeRobot 0.6.1's key layout (transformers' native Florence-2), from the tensor names alone."""
    return any(k.startswith(("vlm.multi_modal_projector.", "vlm.language_model.encoder.")) for k in keys)


def vendored_keys(theirs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A LeRobot 0.6.1 X-VLA state dict (native Florence-2) under the vendored names our model has."""
    out = {}
    for key, value in theirs.items():
        if key == _NATIVE_PROJECTION:
            out["vlm.image_projection"] = value.t().contiguous()
            continue
        for pattern, repl in _NATIVE_TO_VENDORED:
            key, n = pattern.subn(repl, key, count=1)
            if n:
                break
        out[key] = value
    return out


def load_xvla_checkpoint(path) -> XVLA:
    """LeRobot XVLAPolicy `save_pretrained` directory → our model, every key and shape checked."""
    from runtime.checkpoint import key_problems, read_safetensors
    from runtime.family import family_of_config
    from runtime.sources import read_config

    path = Path(path)
    conf = read_config(path)
    family = family_of_config(conf, path / CONFIG_FILE)
    if family.name != "xvla":
        raise CheckpointError(f"{path / CONFIG_FILE} describes {family.label}, not X-VLA; load it with "
                              "runtime.policy.load_bundle (rmuscle picks the family from config.json's type)")
    # Named by what it is, not where it lies: the name is part of the fingerprint packs record.
    cfg = XVLAConfig.from_lerobot(conf, name=str(path)).replace(name="xvla_checkpoint")
    theirs = {k.removeprefix("model."): v for k, v in read_safetensors(path / WEIGHTS_FILE).items()}
    model = XVLA(cfg)
    ours = model.state_dict()
    native = is_native_florence(theirs)
    if native:
        theirs = vendored_keys(theirs)
        theirs.setdefault(_LOGITS_BIAS, torch.zeros_like(ours[_LOGITS_BIAS]))  # its init value: generation only
    if _ENCODER_EMBED in theirs and _SHARED not in theirs:
        theirs[_SHARED] = theirs[_ENCODER_EMBED]
    missing = [k for k in ours if k not in theirs]
    unexpected = sorted(k for k in theirs if k not in ours)
    wrong = [f"{k} (expected {tuple(ours[k].shape)}, got {tuple(theirs[k].shape)})"
             for k in ours if k in theirs and theirs[k].shape != ours[k].shape]
    problems = key_problems(missing, unexpected, wrong)
    if problems:
        raise CheckpointError(f"{path / WEIGHTS_FILE}: {'; '.join(problems)} — it does not match its own config.json; "
                              "re-export it with LeRobot's XVLAPolicy.save_pretrained (`rmuscle new-checkpoint --family xvla` makes a small one)")
    model.load_state_dict({k: theirs[k].to(ours[k].dtype) for k in ours}, strict=True)
    model.checkpoint_path = str(path)
    model.native_florence = native  # the key layout it was saved in (runtime.lerobot_format.xvla_format)
    return model.to_precision(conf.get("dtype", "float32")).eval()


def lerobot_xvla_config(cfg: XVLAConfig, state_dim: int | None = None, cameras: tuple[str, ...] | None = None,
                        normalized: bool = False) -> dict:
    """The `config.json` LeRobot's `PreTrainedConfig.from_pretrained` reads for our X-VLA; `normalized`:
    state and actions in QUANTILES (statistics in the processor files), else IDENTITY, X-VLA's default."""
    cameras = cameras or tuple(f"cam{i}" for i in range(cfg.num_image_views))
    size = [3, cfg.image_size, cfg.image_size]
    features = {f"observation.images.{c}": {"type": "VISUAL", "shape": size} for c in cameras}
    if cfg.use_proprio:
        features["observation.state"] = {"type": "STATE", "shape": [state_dim or cfg.max_state_dim]}
    out = {k: v for k, v in cfg.to_dict().items()
           if k not in ("name", "florence", "action_dim", "num_steps", "image_size")}
    return {"type": "xvla", "n_obs_steps": 1, "input_features": features, "device": "cpu", "use_amp": False,
            "output_features": {"action": {"type": "ACTION", "shape": [cfg.action_dim or cfg.max_action_dim]}},
            "n_action_steps": cfg.chunk_size, "florence_config": copy.deepcopy(cfg.florence),
            "num_denoising_steps": cfg.num_steps, "resize_imgs_with_padding": [cfg.image_size, cfg.image_size],
            "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "QUANTILES" if normalized else "IDENTITY",
                                      "ACTION": "QUANTILES" if normalized else "IDENTITY"}, **out}


def export_xvla_checkpoint(model: XVLA, out, state_dim: int | None = None, cameras: tuple[str, ...] | None = None,
                           normalizer_stats: dict | None = None) -> Path:
    """Write `model` in LeRobot's XVLAPolicy layout; `XVLAPolicy.from_pretrained` loads it strictly.
    `normalizer_stats` ({"observation.state" | "action": {stat: tensor}}) go into LeRobot's normaliser
    processor files, as `runtime.checkpoint.export_checkpoint` writes them."""
    from safetensors.torch import save_file

    from runtime.checkpoint import write_processors

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {"model." + k: v.contiguous() for k, v in model.state_dict().items() if k != _SHARED}
    tensors["model." + _SHARED] = model.state_dict()[_SHARED].clone()  # both names, as LeRobot saves them
    tmp = out / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp), metadata={"format": "pt"})
    tmp.replace(out / WEIGHTS_FILE)
    conf = lerobot_xvla_config(model.cfg, state_dim, cameras, normalized=normalizer_stats is not None)
    (out / CONFIG_FILE).write_text(json.dumps(conf, indent=2))
    if normalizer_stats is not None:
        write_processors(out, normalizer_stats, conf["output_features"]["action"]["shape"][0],
                         conf["input_features"]["observation.state"]["shape"][0])
    return out


def xvla_bundle(path: Path, tokenizer: str | Path | None, lerobot_version: str | None = None):
    """A LeRobot XVLAPolicy checkpoint: the model, BART's tokenizer (`tokenizer`, else the checkpoint's own
    tokenizer.json or vocab.json + merges.txt; never downloaded), the normaliser and the domain id its
    `policy_preprocessor.json` holds (LeRobot's default 0 when it names none)."""
    from runtime.lerobot_format import xvla_format
    from runtime.observation import ObservationSpec
    from runtime.policy import Bundle
    from runtime.preprocess import load_normalizer
    from runtime.sources import checkpoint_features, location, read_config
    from runtime.xvla.model import XVLA
    from runtime.xvla.preprocess import load_bart_tokenizer

    model = XVLA.from_checkpoint(path)
    conf = read_config(path)
    tok = load_bart_tokenizer(tokenizer if tokenizer is not None else path)
    vocab = int(model.cfg.florence["text_config"]["vocab_size"])
    if len(tok) > vocab:
        raise CheckpointError(f"tokenizer {tokenizer or path} has {len(tok)} ids, the model's vocabulary {vocab}: it is "
                              "not this checkpoint's tokenizer; pass the one it was trained with (--tokenizer)")
    cams, state_dim, action_dim = checkpoint_features(conf, model.cfg.max_state_dim, model.dim_action)
    if not cams:
        raise CheckpointError(f"{path / 'config.json'} names no VISUAL input feature; X-VLA needs at least one camera")
    spec = ObservationSpec(cams, model.cfg.image_size, state_dim)
    return Bundle(model, tok, load_normalizer(path, conf), spec, action_dim, source=location(path),
                  meta={"domain_id": preprocessor_domain_id(path, model.cfg.num_domains)},
                  n_action_steps=conf.get("n_action_steps"),
                  format=xvla_format(path, conf, model.native_florence, lerobot_version))


def preprocessor_domain_id(path: Path, num_domains: int) -> int:
    """The domain id LeRobot's `xvla_add_domain_id` step in `policy_preprocessor.json` adds (0, its default,
    when the file or step is absent); one outside the model's domains is refused."""
    from runtime.errors import CheckpointError
    from runtime.preprocess import preprocessor_steps

    pipe = path / "policy_preprocessor.json"
    domain = 0
    for step in preprocessor_steps(path):
        if step.get("registry_name") == "xvla_add_domain_id":
            domain = int((step.get("config") or {}).get("domain_id", 0))
    if not 0 <= domain < num_domains:
        raise CheckpointError(f"{pipe}: domain_id {domain} outside the model's 0..{num_domains - 1}; fix the "
                              "xvla_add_domain_id step")
    return domain
