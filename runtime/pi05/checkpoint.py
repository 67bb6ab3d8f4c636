"""LeRobot pi05 checkpoints ↔ our `Pi05`: one key table used for both load and export.

Layout (LeRobot `save_pretrained`): a directory with `config.json` (draccus PI05Config,
`"type": "pi05"`) and `model.safetensors` (every key under `model.`; the token embedding is
tied to `paligemma.lm_head.weight` and not saved). Traps handled here (DESIGN.md): tied
embeddings, an optional `model.` prefix, mixed bf16/fp32 tensors, the expert's unused
`lm_head`, normaliser statistics in the pre/post-processor safetensors.

We also write `rmuscle_config.json` beside them with our exact sizes, because LeRobot's
config only names the variants `gemma_2b`/`gemma_300m`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from runtime.pi05.config import Pi05Config, from_name, resolve
from runtime.checkpoint import key_problems, listing, read_safetensors, write_processors
from runtime.errors import CheckpointError
from runtime.family import family_of_config
from runtime.lerobot_format import MARKER, PI05_EMBED, PI05_LM_HEAD, LeRobotFormat, pi05_format, safetensors_header
from runtime.sources import CONFIG_FILE, WEIGHTS_FILE, checkpoint_features, read_config
from runtime.pi05.model import Pi05, param_dtype

PALI = "paligemma_with_expert.paligemma.model."
VIS = PALI + "vision_tower.vision_model."
LANG = PALI + "language_model."
EXPERT = "paligemma_with_expert.gemma_expert.model."
LM_HEAD = PI05_LM_HEAD
EXPERT_LM_HEAD = "paligemma_with_expert.gemma_expert.lm_head.weight"

# ours (with {} for a layer index) → LeRobot's (without the `model.` prefix)
KEY_TABLE: dict[str, str] = {
    "vision.patch_embed.weight": VIS + "embeddings.patch_embedding.weight",
    "vision.patch_embed.bias": VIS + "embeddings.patch_embedding.bias",
    "vision.pos_embed": VIS + "embeddings.position_embedding.weight",
    "vision.layers.{}.norm1.weight": VIS + "encoder.layers.{}.layer_norm1.weight",
    "vision.layers.{}.norm1.bias": VIS + "encoder.layers.{}.layer_norm1.bias",
    "vision.layers.{}.norm2.weight": VIS + "encoder.layers.{}.layer_norm2.weight",
    "vision.layers.{}.norm2.bias": VIS + "encoder.layers.{}.layer_norm2.bias",
    **{f"vision.layers.{{}}.{p}.{wb}": VIS + f"encoder.layers.{{}}.self_attn.{p}.{wb}"
       for p in ("q_proj", "k_proj", "v_proj", "out_proj") for wb in ("weight", "bias")},
    **{f"vision.layers.{{}}.mlp.{p}.{wb}": VIS + f"encoder.layers.{{}}.mlp.{p}.{wb}"
       for p in ("fc1", "fc2") for wb in ("weight", "bias")},
    "vision.post_norm.weight": VIS + "post_layernorm.weight",
    "vision.post_norm.bias": VIS + "post_layernorm.bias",
    "projector.weight": PALI + "multi_modal_projector.linear.weight",
    "projector.bias": PALI + "multi_modal_projector.linear.bias",
    "embed_tokens.weight": LM_HEAD,  # tied: LeRobot saves only lm_head
    "vlm_norm.weight": LANG + "norm.weight",
    "vlm_layers.{}.attn_norm.weight": LANG + "layers.{}.input_layernorm.weight",
    "vlm_layers.{}.ffn_norm.weight": LANG + "layers.{}.post_attention_layernorm.weight",
    **{f"{tower}_layers.{{}}.attn.{p}.weight": f"{prefix}layers.{{}}.self_attn.{p}.weight"
       for tower, prefix in (("vlm", LANG), ("expert", EXPERT)) for p in ("q_proj", "k_proj", "v_proj", "o_proj")},
    **{f"{tower}_layers.{{}}.ffn.{p}.weight": f"{prefix}layers.{{}}.mlp.{p}.weight"
       for tower, prefix in (("vlm", LANG), ("expert", EXPERT)) for p in ("gate_proj", "up_proj", "down_proj")},
    **{f"expert_layers.{{}}.{ours}.dense.{wb}": EXPERT + f"layers.{{}}.{theirs}.dense.{wb}"
       for ours, theirs in (("attn_norm", "input_layernorm"), ("ffn_norm", "post_attention_layernorm"))
       for wb in ("weight", "bias")},
    "expert_norm.dense.weight": EXPERT + "norm.dense.weight",
    "expert_norm.dense.bias": EXPERT + "norm.dense.bias",
    **{f"{p}.{wb}": f"{p}.{wb}" for p in ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")
       for wb in ("weight", "bias")},
}

# Keys a LeRobot checkpoint may hold that our model deliberately has no use for.
SKIP_KEYS = (
    EXPERT_LM_HEAD,  # the expert never decodes tokens
    PI05_EMBED,  # the embedding, when saved apart from lm_head (map_state_dict uses it then)
)

OURS_FILE = "rmuscle_config.json"


def _expand(cfg: Pi05Config) -> dict[str, str]:
    """Our full parameter names → LeRobot's, for every layer of `cfg`."""
    depth = {"vision": cfg.vision.depth, "vlm": cfg.vlm.depth, "expert": cfg.expert.depth}
    out = {}
    for ours, theirs in KEY_TABLE.items():
        if "{}" in ours:
            for i in range(depth[ours.split("_")[0].split(".")[0]]):
                out[ours.format(i)] = theirs.format(i)
        else:
            out[ours] = theirs
    return out


# ----------------------------------------------------------------------------- load
def read_lerobot_config(path: Path) -> dict[str, Any]:
    """A π0.5 checkpoint's `config.json`; other policy types are refused naming what runs them."""
    conf = read_config(path)
    f = path / CONFIG_FILE
    family = family_of_config(conf, f)  # an unknown type is refused listing the known ones
    if family.name != "pi05":
        raise CheckpointError(f"{f} is an {family.label} checkpoint, not π0.5: every rmuscle command runs it as --model DIR "
                              "(runtime.policy.load_bundle in Python)")
    return conf


def config_for(path: Path, conf: dict[str, Any], override: str | Pi05Config | None) -> Pi05Config:
    if override is not None:
        base = resolve(override)
    elif (path / OURS_FILE).is_file():
        return Pi05Config.from_dict(json.loads((path / OURS_FILE).read_text()))
    elif (conf.get("paligemma_variant"), conf.get("action_expert_variant")) == ("gemma_2b", "gemma_300m"):
        base = from_name("pi05")
    else:
        raise CheckpointError(f"{path / CONFIG_FILE}: variants {conf.get('paligemma_variant')!r}/"
                              f"{conf.get('action_expert_variant')!r} have no known sizes; pass --config NAME (tiny, bench, pi05, …)")
    res = conf.get("image_resolution") or [base.vision.image_size] * 2
    cams = sum(1 for f in (conf.get("input_features") or {}).values() if f.get("type") == "VISUAL")
    return base.replace(
        chunk_size=conf.get("chunk_size", base.chunk_size),
        max_action_dim=conf.get("max_action_dim", base.max_action_dim),
        max_state_dim=conf.get("max_state_dim", base.max_state_dim),
        num_steps=conf.get("num_inference_steps", base.num_steps),
        tokenizer_max_length=conf.get("tokenizer_max_length", base.tokenizer_max_length),
        min_period=conf.get("min_period", base.min_period),
        max_period=conf.get("max_period", base.max_period),
        num_cameras=cams + conf.get("empty_cameras", 0) or base.num_cameras,
        vision=base.vision.__class__(**{**base.vision.__dict__, "image_size": int(res[0])}),
    )


def map_state_dict(raw: dict[str, torch.Tensor], cfg: Pi05Config, where: Path) -> dict[str, torch.Tensor]:
    """LeRobot state dict → ours, checking every key and shape and reporting all problems at once."""
    theirs = {k.removeprefix("model."): v for k, v in raw.items()}
    wanted = _expand(cfg)
    if PI05_EMBED in theirs:  # saved apart (LeRobot >= 0.5 trains it; lm_head gets no gradient)
        wanted["embed_tokens.weight"] = PI05_EMBED
    with torch.device("meta"):
        reference = Pi05(cfg).state_dict()
    missing = [t for t in wanted.values() if t not in theirs]
    known = set(wanted.values()) | set(SKIP_KEYS) | {LM_HEAD}
    unexpected = sorted(k for k in theirs if k not in known)
    mismatched = [f"{t} (expected {tuple(reference[o].shape)}, got {tuple(theirs[t].shape)})"
                  for o, t in wanted.items() if t in theirs and theirs[t].shape != reference[o].shape]
    problems = key_problems(missing, unexpected, mismatched)
    if problems:
        raise CheckpointError(f"{where}: {'; '.join(problems)} — is this checkpoint of config "
                              f"{cfg.name!r}? pass --config NAME (one of tiny, bench, pi05) or re-export it")
    return {o: theirs[t].to(param_dtype(o, cfg)) for o, t in wanted.items()}  # mixed bf16/fp32 → the policy's


def load_checkpoint(path, config: str | Pi05Config | None = None, lerobot_version: str | None = None) -> Pi05:
    return load_pi05(path, config, lerobot_version)[0]


def load_pi05(path, config: str | Pi05Config | None = None,
              lerobot_version: str | None = None) -> tuple[Pi05, LeRobotFormat]:
    """A LeRobot π0.5 checkpoint → our model and the format of the LeRobot that wrote it
    (runtime/lerobot_format.py; `lerobot_version` settles what the files cannot)."""
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path} is not a directory; pass a LeRobot pi05 checkpoint directory")
    conf = read_lerobot_config(path)
    raw = read_safetensors(path / WEIGHTS_FILE)
    theirs = {k.removeprefix("model."): v for k, v in raw.items()}
    differ = None
    if PI05_EMBED in theirs and LM_HEAD in theirs:
        a, b = theirs[PI05_EMBED], theirs[LM_HEAD]
        differ = a.shape != b.shape or not torch.equal(a, b)
    keys, metadata = safetensors_header(path / WEIGHTS_FILE)
    fmt = pi05_format(path, conf, keys, metadata, checkpoint_features(conf, 0, 0)[2], lerobot_version,
                      embeddings_differ=differ)
    cfg = config_for(path, conf, config)
    if fmt.vision_fp32:
        cfg = cfg.replace(vision_fp32=True)
    weights = map_state_dict(raw, cfg, path / WEIGHTS_FILE)
    with torch.device("meta"):
        model = Pi05(cfg)
    model.load_state_dict(weights, strict=True, assign=True)
    left = [n for n, p in model.named_parameters() if p.is_meta]
    if left:
        raise CheckpointError(f"{path}: parameters left unloaded: {listing(left)}")
    model.checkpoint_path = str(path)
    return model.eval(), fmt


# ----------------------------------------------------------------------------- export
def lerobot_config_dict(cfg: Pi05Config, action_dim: int, state_dim: int,
                        cameras: tuple[str, ...] | None = None, normalized: bool = True) -> dict[str, Any]:
    """The `config.json` LeRobot's `PreTrainedConfig.from_pretrained` reads for our model."""
    size = cfg.vision.image_size
    cameras = cameras or tuple(f"cam{i}" for i in range(cfg.num_cameras))
    features = {f"observation.images.{c}": {"type": "VISUAL", "shape": [3, size, size]} for c in cameras}
    features["observation.state"] = {"type": "STATE", "shape": [state_dim]}
    mode = "QUANTILES" if normalized else "IDENTITY"
    return {
        "type": "pi05", "n_obs_steps": 1, "input_features": features,
        "output_features": {"action": {"type": "ACTION", "shape": [action_dim]}},
        "device": "cpu", "use_amp": False,
        "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "dtype": cfg.dtype,
        "chunk_size": cfg.chunk_size, "n_action_steps": cfg.chunk_size,
        "max_state_dim": cfg.max_state_dim, "max_action_dim": cfg.max_action_dim,
        "num_inference_steps": cfg.num_steps, "image_resolution": [size, size],
        "tokenizer_max_length": cfg.tokenizer_max_length,
        "min_period": cfg.min_period, "max_period": cfg.max_period,
        "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": mode, "ACTION": mode},
    }


def export_checkpoint(model: Pi05, out, action_dim: int | None = None, state_dim: int | None = None,
                      cameras: tuple[str, ...] | None = None, normalizer_stats: dict | None = None,
                      tokenizer: str | Path | None = None) -> Path:
    """Write `model` in LeRobot's layout (plus `rmuscle_config.json`); LeRobot loads it as is.

    `normalizer_stats` ({"observation.state" | "action": {stat: array}}, QUANTILES) go into LeRobot's
    pre/post-processor files; without them the config says IDENTITY, so nothing pretends to normalise.
    `tokenizer` (a SentencePiece `.model` or our `.json`) is copied beside the weights."""
    import shutil

    from safetensors.torch import save_file

    cfg = model.cfg
    if cfg.vision_fp32:
        raise CheckpointError("export writes LeRobot 0.4's layout and conventions; this model came from a LeRobot "
                              ">= 0.5 checkpoint, whose own directory is the one to keep")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ours = model.state_dict()
    tensors = {"model." + theirs: ours[o].contiguous() for o, theirs in _expand(cfg).items()}
    # LeRobot's strict load wants the tied embedding under its own name too, and the expert
    # lm_head (a parameter it never uses): without them it loads, but reports missing keys.
    tensors["model." + PI05_EMBED] = ours["embed_tokens.weight"].clone()
    tensors["model." + EXPERT_LM_HEAD] = torch.zeros(cfg.vocab_size, cfg.expert.width, dtype=ours["projector.weight"].dtype)
    # the marker says which LeRobot's conventions the export follows: its tied embeddings are saved twice,
    # which alone would not tell 0.4 from 0.5.0 (runtime/lerobot_format.py)
    save_file(tensors, str(out / WEIGHTS_FILE), metadata={"format": "pt", MARKER: "0.4"})
    action_dim, state_dim = action_dim or cfg.max_action_dim, state_dim or cfg.max_state_dim
    conf = lerobot_config_dict(cfg, action_dim, state_dim, cameras, normalized=normalizer_stats is not None)
    (out / CONFIG_FILE).write_text(json.dumps(conf, indent=2))
    (out / OURS_FILE).write_text(json.dumps(cfg.to_dict(), indent=2))
    if normalizer_stats is not None:
        write_processors(out, normalizer_stats, action_dim, state_dim)
    if tokenizer is not None:
        shutil.copy(tokenizer, out / ("tokenizer.model" if str(tokenizer).endswith(".model") else "tokenizer.json"))
    return out


def checkpoint_bundle(path: Path, config: str | None, tokenizer: str | Path | None, lerobot_version: str | None):
    """A LeRobot pi05 checkpoint directory → runtime.policy.Bundle: the model in the conventions of the LeRobot that
    wrote it, its tokenizer (never a default), its normaliser, cameras and action size."""
    from runtime.pi05.preprocess import observation_spec
    from runtime.policy import Bundle
    from runtime.preprocess import load_normalizer
    from runtime.sources import location

    model, fmt = load_pi05(path, config, lerobot_version)
    conf = read_lerobot_config(path)
    cams, state_dim, action_dim = checkpoint_features(conf, model.cfg.max_state_dim, model.cfg.max_action_dim)
    return Bundle(model, checkpoint_tokenizer(path, tokenizer, model.cfg.vocab_size), load_normalizer(path, conf),
                  observation_spec(model.cfg, state_dim, cams or None), action_dim, source=location(path),
                  n_action_steps=conf.get("n_action_steps"), format=fmt)


def checkpoint_tokenizer(path: Path, explicit: str | Path | None, vocab_size: int):
    """`explicit`, else the checkpoint's `tokenizer.model` (SentencePiece) or `tokenizer.json` (the
    embedded family's own vocabulary); never a default. Its ids must fit the model's vocabulary."""
    from runtime.pi05.preprocess import load_tokenizer

    found = next((p for p in (path / "tokenizer.model", path / "tokenizer.json") if p.is_file()), None)
    if explicit is None and found is None:
        raise CheckpointError(f"{path} holds no tokenizer (LeRobot's save_pretrained writes none); pass --tokenizer "
                              "PATH to PaliGemma's SentencePiece tokenizer.model, or copy it into the checkpoint directory")
    tok = load_tokenizer(explicit if explicit is not None else found)
    if tok.vocab_size > vocab_size:
        raise CheckpointError(f"tokenizer {explicit or found} has {tok.vocab_size} ids, the model's vocabulary {vocab_size}: "
                              "it is not this checkpoint's tokenizer; pass the one it was trained with (--tokenizer)")
    return tok
