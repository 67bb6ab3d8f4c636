"""GR00T N1.6 weights in Isaac-GR00T's layout (`Gr00tN1d6`'s state dict): strict loading, naming what does not fit.

Isaac-GR00T wraps Eagle as `backbone.model` (vision tower `vision_model.vision_model`, connector `mlp1`, language
model `language_model.model`, whose `lm_head` GR00T never runs) and keeps the head as `action_head`.
"""

from __future__ import annotations

import numpy as np
import torch

from runtime.checkpoint import key_problems
from runtime.errors import CheckpointError
from runtime.groot.model import GrootN16

# Isaac-GR00T prefix → ours; first match wins
_PREFIXES = (("backbone.model.vision_model.vision_model.", "backbone.vision_model."),
             ("backbone.model.mlp1.", "backbone.mlp1."),
             ("backbone.model.language_model.model.", "backbone.language_model."),
             ("action_head.", "action_head."))
_UNUSED = ("backbone.model.language_model.lm_head.weight",)  # text generation's; GR00T reads hidden states


def our_keys(theirs: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """An Isaac-GR00T state dict under our names → (mapped, keys of no part of ours)."""
    out, unknown = {}, []
    for key, value in theirs.items():
        if key in _UNUSED:
            continue
        for theirs_prefix, ours in _PREFIXES:
            if key.startswith(theirs_prefix):
                out[ours + key[len(theirs_prefix):]] = value
                break
        else:
            unknown.append(key)
    return out, unknown


def isaac_keys(model: GrootN16) -> dict[str, torch.Tensor]:
    """Our state dict under Isaac-GR00T's names (`our_keys`' inverse, without the unused lm_head)."""
    out = {}
    for key, value in model.state_dict().items():
        for theirs_prefix, ours in _PREFIXES:
            if key.startswith(ours):
                out[theirs_prefix + key[len(ours):]] = value
                break
    return out


def load_isaac_state_dict(model: GrootN16, theirs: dict[str, torch.Tensor], source: str = "the checkpoint") -> GrootN16:
    """Load an Isaac-GR00T `Gr00tN1d6` state dict strictly: any missing, unknown or misshapen key is refused, named."""
    mapped, unknown = our_keys(theirs)
    ours = model.state_dict()
    missing = sorted(k for k in ours if k not in mapped)
    unexpected = sorted(unknown + [k for k in mapped if k not in ours])
    mismatched = sorted(f"{k} {tuple(v.shape)} (this config: {tuple(ours[k].shape)})" for k, v in mapped.items()
                        if k in ours and tuple(v.shape) != tuple(ours[k].shape))
    problems = key_problems(missing, unexpected, mismatched)
    if problems:
        raise CheckpointError(f"{source} is not a GR00T N1.6 checkpoint of config {model.cfg.name} in Isaac-GR00T's "
                              f"layout: {'; '.join(problems)}; pick the config its config.json describes")
    model.load_state_dict({k: v.to(ours[k].dtype) for k, v in mapped.items()}, strict=True)
    return model


# ----------------------------------------------------------------------------- a checkpoint directory
RELEASED_BACKBONE = "nvidia/Eagle-Block2A-2B-v2"
# Eagle-Block2A-2B-v2's constants that its weights' shapes do not carry (its config.json): SigLIP2's heads and norm
# eps, Qwen3-1.7B's RoPE base and RMSNorm eps; used for the released widths when no Eagle config.json is given
_RELEASED_CONSTANTS = {"vit_heads": 16, "vit_eps": 1e-6, "rope_theta": 1_000_000.0, "rms_eps": 1e-6}
EAGLE_CONFIG = "eagle_config.json"
_VIT = "backbone.model.vision_model.vision_model."
_LLM = "backbone.model.language_model.model."


def _weight_files(path) -> list:
    from pathlib import Path

    from runtime.groot.processor import read_json

    path = Path(path)
    if (path / "model.safetensors").is_file():
        return [path / "model.safetensors"]
    index = path / "model.safetensors.index.json"
    if not index.is_file():
        raise CheckpointError(f"{path} holds neither model.safetensors nor model.safetensors.index.json: a GR00T N1.6 "
                              "checkpoint keeps its weights there (Isaac-GR00T's save_pretrained writes them)")
    shards = sorted(set(read_json(index, "weight index").get("weight_map", {}).values()))
    missing = [s for s in shards if not (path / s).is_file()]
    if not shards or missing:
        raise CheckpointError(f"{index} names {'no shards' if not shards else 'missing shards: ' + ', '.join(missing)}; "
                              "copy or download the checkpoint again")
    return [path / s for s in shards]


def _shapes(files) -> dict[str, tuple[int, ...]]:
    """Every tensor's shape, from the files' headers alone."""
    from runtime.lerobot_format import read_safetensors_header

    return {k: tuple(v["shape"]) for f in files for k, v in read_safetensors_header(f).items() if k != "__metadata__"}


def _count(shapes: dict, prefix: str) -> int:
    return len({k[len(prefix):].split(".")[0] for k in shapes if k.startswith(prefix)})


def config_from_checkpoint(path, eagle=None):
    """A GR00T N1.6 checkpoint directory's GrootConfig: the action head's sizes from Isaac-GR00T's config.json, the
    backbone's from its weights' shapes, and what shapes do not carry (attention heads, norm eps, RoPE base) from
    Eagle's config.json in `eagle` (a directory), else Eagle-Block2A-2B-v2's released values at its widths."""
    import math
    from pathlib import Path

    from runtime.groot.config import GrootConfig
    from runtime.groot.processor import read_json

    path = Path(path)
    f = path / "config.json"
    conf = read_json(f, "Gr00tN1d6Config")
    if conf.get("model_type") not in ("Gr00tN1d6", "gr00t_n1d6"):
        raise CheckpointError(f"{f} describes a {conf.get('model_type')!r} model, not GR00T N1.6 ('Gr00tN1d6')")
    dit = conf.get("diffusion_model_cfg") or {}
    refusals = [(not conf.get("use_alternate_vl_dit", True), "a plain DiT head (use_alternate_vl_dit false)"),
                (not dit.get("interleave_self_attention", True), "no interleaved self-attention"),
                (dit.get("norm_type", "ada_norm") != "ada_norm", f"norm_type {dit.get('norm_type')!r}"),
                (bool(conf.get("reproject_vision", False)), "reproject_vision"),
                (conf.get("backbone_model_type", "eagle") != "eagle", f"backbone {conf.get('backbone_model_type')!r}")]
    for bad, what in refusals:
        if bad:
            raise CheckpointError(f"{f}: {what}; rMuscle runs GR00T N1.6's AlternateVLDiT head on Eagle")
    hidden = int(conf.get("hidden_size", 1024))
    if int(dit.get("output_dim", hidden)) != hidden:
        raise CheckpointError(f"{f}: the DiT's output_dim {dit.get('output_dim')} differs from hidden_size {hidden}")
    shapes = _shapes(_weight_files(path))
    need = [f"{_VIT}embeddings.patch_embedding.weight", f"{_VIT}embeddings.position_embedding.weight",
            f"{_VIT}encoder.layers.0.mlp.fc1.weight", "backbone.model.mlp1.0.weight", f"{_LLM}embed_tokens.weight",
            f"{_LLM}layers.0.self_attn.q_norm.weight", f"{_LLM}layers.0.self_attn.q_proj.weight",
            f"{_LLM}layers.0.self_attn.k_proj.weight", f"{_LLM}layers.0.mlp.gate_proj.weight"]
    absent = [k for k in need if k not in shapes]
    if absent:
        raise CheckpointError(f"{path}'s weights lack {', '.join(absent[:3])}: not Isaac-GR00T's Gr00tN1d6 layout")
    vit_hidden, patch_in = shapes[need[0]]
    patch = math.isqrt(patch_in // 3)
    grid = math.isqrt(shapes[need[1]][0])
    unshuffle = math.isqrt(shapes[need[3]][0] // vit_hidden)
    vocab, width = shapes[need[4]]
    if width != int(conf.get("backbone_embedding_dim", 2048)):
        raise CheckpointError(f"{f}: backbone_embedding_dim {conf.get('backbone_embedding_dim', 2048)} differs from "
                              f"the weights' LLM width {width}; re-export the checkpoint")
    llm_head_dim = shapes[need[5]][0]
    llm_layers = _count(shapes, f"{_LLM}layers.")
    select = int(conf.get("select_layer", llm_layers))
    if llm_layers != select:
        raise CheckpointError(f"{f} selects LLM layer {select}; the weights hold {llm_layers} layers (Isaac-GR00T "
                              "saves the LLM cut to select_layer); re-export the checkpoint")
    constants = dict(_RELEASED_CONSTANTS)
    # Eagle's directory, else what rMuscle writes beside the small checkpoints it makes (export_groot_checkpoint)
    eagle_conf = Path(eagle) / "config.json" if eagle is not None else path / EAGLE_CONFIG
    if eagle_conf is not None and eagle_conf.is_file():
        e = read_json(eagle_conf, "Eagle config")
        v, t = e.get("vision_config") or {}, e.get("text_config") or {}
        constants.update({k: type(constants[k])(x) for k, x in (("vit_heads", v.get("num_attention_heads")),
                          ("vit_eps", v.get("layer_norm_eps")), ("rope_theta", t.get("rope_theta")),
                          ("rms_eps", t.get("rms_norm_eps"))) if x is not None})
    elif (vit_hidden, width) != (1152, 2048) or conf.get("model_name", RELEASED_BACKBONE) != RELEASED_BACKBONE:
        raise CheckpointError(f"{path}'s backbone is not {RELEASED_BACKBONE} at its released widths (SigLIP2 "
                              f"{vit_hidden}, Qwen3 {width}): pass --tokenizer DIR, its Eagle directory, whose "
                              "config.json gives the attention heads and norms")
    # named by what it is, not where it lies: the name is part of the fingerprint packs record
    return GrootConfig(
        name="groot_checkpoint", hidden_size=hidden, input_embedding_dim=int(conf.get("input_embedding_dim", 1536)),
        backbone_embedding_dim=int(conf.get("backbone_embedding_dim", 2048)), num_layers=int(dit.get("num_layers", 32)),
        num_heads=int(dit.get("num_attention_heads", 32)), head_dim=int(dit.get("attention_head_dim", 48)),
        attend_text_every_n_blocks=int(conf.get("attend_text_every_n_blocks", 2)),
        max_state_dim=int(conf.get("max_state_dim", 29)), max_action_dim=int(conf.get("max_action_dim", 29)),
        action_horizon=int(conf.get("action_horizon", 16)), max_seq_len=int(conf.get("max_seq_len", 1024)),
        max_num_embodiments=int(conf.get("max_num_embodiments", 32)),
        num_inference_timesteps=int(conf.get("num_inference_timesteps", 4)),
        num_timestep_buckets=int(conf.get("num_timestep_buckets", 1000)), use_vlln=bool(conf.get("use_vlln", True)),
        add_pos_embed=bool(conf.get("add_pos_embed", True)), llm_layers=llm_layers,
        llm_heads=shapes[need[6]][0] // llm_head_dim, llm_kv_heads=shapes[need[7]][0] // llm_head_dim,
        llm_head_dim=llm_head_dim, llm_mlp_dim=shapes[need[8]][0], vocab_size=vocab, rope_theta=constants["rope_theta"],
        rms_eps=constants["rms_eps"], vit_hidden=vit_hidden, vit_layers=_count(shapes, f"{_VIT}encoder.layers."),
        vit_heads=constants["vit_heads"], vit_mlp_dim=shapes[need[2]][0], patch_size=patch, vit_grid=grid,
        unshuffle=unshuffle, vit_eps=constants["vit_eps"])


def load_checkpoint(path, image_token_index: int, eagle=None) -> GrootN16:
    """A GR00T N1.6 checkpoint directory (Isaac-GR00T's config.json + model.safetensors, or its sharded index) →
    GrootN16, loaded strictly; `image_token_index` is the tokenizer's <IMG_CONTEXT> id (runtime.groot.preprocess)."""
    from runtime.checkpoint import read_safetensors

    cfg = config_from_checkpoint(path, eagle)
    theirs = {}
    for f in _weight_files(path):
        theirs.update(read_safetensors(f))
    model = GrootN16(cfg, image_token_index)
    return load_isaac_state_dict(model, theirs, str(path)).eval()


# ----------------------------------------------------------------------------- writing one (new-checkpoint, export)
def isaac_config(cfg) -> dict:
    """The Gr00tN1d6Config fields Isaac-GR00T writes to config.json, at `cfg`'s sizes."""
    return {"model_type": "Gr00tN1d6", "model_name": RELEASED_BACKBONE, "backbone_model_type": "eagle",
            "backbone_embedding_dim": cfg.backbone_embedding_dim, "select_layer": cfg.llm_layers,
            "reproject_vision": False, "max_state_dim": cfg.max_state_dim, "max_action_dim": cfg.max_action_dim,
            "action_horizon": cfg.action_horizon, "hidden_size": cfg.hidden_size,
            "input_embedding_dim": cfg.input_embedding_dim, "add_pos_embed": cfg.add_pos_embed, "use_vlln": cfg.use_vlln,
            "max_seq_len": cfg.max_seq_len, "use_alternate_vl_dit": True,
            "attend_text_every_n_blocks": cfg.attend_text_every_n_blocks,
            "diffusion_model_cfg": {"num_layers": cfg.num_layers, "num_attention_heads": cfg.num_heads,
                                    "attention_head_dim": cfg.head_dim, "norm_type": "ada_norm",
                                    "output_dim": cfg.hidden_size, "interleave_self_attention": True},
            "num_inference_timesteps": cfg.num_inference_timesteps, "num_timestep_buckets": cfg.num_timestep_buckets,
            "max_num_embodiments": cfg.max_num_embodiments}


def eagle_config(cfg) -> dict:
    """What Eagle's config.json says that the weights' shapes do not: attention heads, norm eps, RoPE base."""
    return {"vision_config": {"num_attention_heads": cfg.vit_heads, "layer_norm_eps": cfg.vit_eps},
            "text_config": {"rope_theta": cfg.rope_theta, "rms_norm_eps": cfg.rms_eps}}


def export_groot_checkpoint(model: GrootN16, out, *, cameras, state_dim: int, action_dim: int, stats: dict,
                            image_size: int, tokenizer_dir, tag: str) -> None:
    """`model` as Isaac-GR00T saves a fine-tuned N1.6 for one robot: config.json and model.safetensors beside the
    processor's files (`write_processor_files`)."""
    import json
    from pathlib import Path

    from safetensors.torch import save_file

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(isaac_config(model.cfg), indent=1) + "\n")
    save_file({k: v.contiguous() for k, v in isaac_keys(model).items()}, str(out / "model.safetensors"))
    write_processor_files(out, model.cfg, cameras=cameras, stats=stats, image_size=image_size,
                          tokenizer_dir=tokenizer_dir, tag=tag)


def write_processor_files(out, cfg, *, cameras, stats: dict, image_size: int, tokenizer_dir, tag: str) -> None:
    """The processor's config for one embodiment `tag` (the cameras, one state group and one action group of the
    whole vectors, q01/q99 normalised as LeRobot's quantile normaliser does, the horizon's action rows; images scaled
    to `image_size`), its statistics from `stats` ({"observation.state" | "action": {min, max, mean, std, q01,
    q99}}), the embodiment's projector index, and the tokenizer files in `tokenizer_dir` with Eagle's constants."""
    import json
    import shutil
    from pathlib import Path

    from runtime.groot.processor import CONFIG_FILE, EMBODIMENT_FILE, PREREGISTERED, STATISTICS_FILE

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    index = min(PREREGISTERED.get(tag, 0), cfg.max_num_embodiments - 1)

    def modality(keys, deltas=(0,)):
        return {"delta_indices": list(deltas), "modality_keys": list(keys), "sin_cos_embedding_keys": None,
                "mean_std_embedding_keys": None, "action_configs": None}

    kwargs = {"modality_configs": {tag: {"video": modality(cameras), "state": modality(["state"]),
                                         "action": modality(["action"], range(cfg.action_horizon)),
                                         "language": modality(["annotation.human.task_description"])}},
              "use_percentiles": True, "clip_outliers": True, "apply_sincos_state_encoding": False,
              "use_relative_action": False, "formalize_language": True, "max_state_dim": cfg.max_state_dim,
              "max_action_dim": cfg.max_action_dim, "max_action_horizon": cfg.action_horizon,
              "use_albumentations": True, "shortest_image_edge": int(image_size), "crop_fraction": 0.95}
    (out / CONFIG_FILE).write_text(json.dumps({"processor_class": "Gr00tN1d6Processor", "processor_kwargs": kwargs},
                                              indent=1) + "\n")
    plain = {k: {s: [float(x) for x in np.asarray(v, np.float64).reshape(-1)] for s, v in st.items()}
             for k, st in stats.items()}
    (out / STATISTICS_FILE).write_text(json.dumps({tag: {"state": {"state": plain["observation.state"]},
                                                         "action": {"action": plain["action"]}}}) + "\n")
    (out / EMBODIMENT_FILE).write_text(json.dumps({tag: index}) + "\n")
    for f in ("tokenizer.json", "tokenizer_config.json"):
        shutil.copy(Path(tokenizer_dir) / f, out / f)
    (out / EAGLE_CONFIG).write_text(json.dumps(eagle_config(cfg), indent=1) + "\n")
