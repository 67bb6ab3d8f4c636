"""A golden fixture from LeRobot 0.6.1's GR00T N1.7 action head (`lerobot.policies.groot.groot_n1_7`): its
AlternateVLDiT blocks, time encoder and output head, per-embodiment projections and its whole 4-step
`get_action_with_features`, at GR00T N1.6's tiny sizes (`groot_tiny`), random weights, seeded inputs.

N1.7's head is N1.6's block structure (even blocks cross-attend to the text tokens at idx % 4 == 0 or the image
tokens at idx % 4 == 2, odd blocks self-attend, AdaLN on the time bucket, the state token first, Euler steps);
what differs (the Qwen3-VL backbone, state histories, a VL self-attention stack) is left out: one state frame and
no VL self-attention layers. Runs only in the reference environment (tools/lerobot06/setup DIR, plus
`pip install diffusers`, LeRobot's `groot` extra), never in the user's install:

    /work/lr06/bin/python tools/lerobot06/make_groot_fixture.py tests/fixtures/lerobot06/groot_n17
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))  # our named sizes only (no model of ours runs here)

from runtime.groot.config import groot_config  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", type=Path)
    out = p.parse_args().out
    import lerobot
    from lerobot.policies.groot.groot_n1_7 import GR00TN17ActionHead, GR00TN17Config
    from safetensors.torch import save_file
    from transformers.feature_extraction_utils import BatchFeature

    cfg = groot_config("groot_tiny")
    conf = GR00TN17Config(
        hidden_size=cfg.hidden_size, input_embedding_dim=cfg.input_embedding_dim,
        backbone_embedding_dim=cfg.backbone_embedding_dim, max_state_dim=cfg.max_state_dim,
        max_action_dim=cfg.max_action_dim, action_horizon=cfg.action_horizon, max_seq_len=cfg.max_seq_len,
        max_num_embodiments=cfg.max_num_embodiments, num_inference_timesteps=cfg.num_inference_timesteps,
        num_timestep_buckets=cfg.num_timestep_buckets, attend_text_every_n_blocks=cfg.attend_text_every_n_blocks,
        state_history_length=1, vl_self_attention_cfg={"num_layers": 0}, use_vlln=True, add_pos_embed=True,
        diffusion_model_cfg={"positional_embeddings": None, "num_layers": cfg.num_layers,
                             "num_attention_heads": cfg.num_heads, "attention_head_dim": cfg.head_dim,
                             "norm_type": "ada_norm", "dropout": 0.0, "final_dropout": True,
                             "output_dim": cfg.hidden_size, "interleave_self_attention": True})
    head = GR00TN17ActionHead(conf).eval()
    g = torch.Generator().manual_seed(23)
    with torch.no_grad():  # every parameter random: a zero-initialised bias would hide a swapped one
        for prm in head.parameters():
            prm.copy_(0.2 * torch.randn(prm.shape, generator=g))
    B, S = 2, 11
    vl = torch.randn(B, S, cfg.backbone_embedding_dim, generator=g)
    image_mask = torch.zeros(B, S, dtype=torch.bool)
    image_mask[:, 2:7] = True
    attention_mask = torch.ones(B, S, dtype=torch.bool)
    attention_mask[1, -2:] = False  # the second sample is padded
    state = torch.randn(B, 1, cfg.max_state_dim, generator=g)
    ids = torch.tensor([0, 2])
    x = torch.randn(B, 1 + cfg.action_horizon, cfg.input_embedding_dim, generator=g)
    t = torch.tensor([0, 750])
    tensors = {f"head.{k}": v.contiguous() for k, v in head.state_dict().items()}
    with torch.no_grad():
        dit = head.model
        temb = dit.timestep_encoder(t)
        tensors |= {"vl": vl, "image_mask": image_mask, "attention_mask": attention_mask, "state": state, "ids": ids,
                    "x": x, "t": t, "temb": temb}
        text, image = (~image_mask) & attention_mask, image_mask & attention_mask
        for i, block in enumerate(dit.transformer_blocks):  # each block alone on the same input
            if i % 2:
                y = block(x, attention_mask=None, encoder_hidden_states=None, encoder_attention_mask=None, temb=temb)
            else:
                mask = text if i % (2 * cfg.attend_text_every_n_blocks) == 0 else image
                y = block(x, attention_mask=None, encoder_hidden_states=head.vlln(vl), encoder_attention_mask=mask,
                          temb=temb)
            tensors[f"block{i}"] = y
        tensors["dit"] = dit(hidden_states=x, encoder_hidden_states=head.vlln(vl), timestep=t, image_mask=image_mask,
                             backbone_attention_mask=attention_mask)
        tensors["state_features"] = head.state_encoder(state, ids)
        tensors["a"] = torch.randn(B, cfg.action_horizon, cfg.max_action_dim, generator=g)
        tensors["action_features"] = head.action_encoder(tensors["a"], t, ids)
        backbone = BatchFeature(data={"backbone_features": vl, "image_mask": image_mask,
                                      "backbone_attention_mask": attention_mask})
        action_input = BatchFeature(data={"state": state, "embodiment_id": ids})
        feats = head._encode_features(backbone, action_input)
        torch.manual_seed(31)  # get_action_with_features draws its noise from the global generator: the same draw
        tensors["noise"] = torch.randn(B, cfg.action_horizon, cfg.max_action_dim)
        torch.manual_seed(31)
        tensors["actions"] = head.get_action_with_features(feats.backbone_features, feats.state_features, ids,
                                                           backbone, action_input).action_pred
    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(out / "golden.safetensors"))
    (out / "golden.json").write_text(json.dumps({"lerobot": lerobot.__version__, "torch": torch.__version__,
                                                 "config": "groot_tiny", "head": "GR00TN17ActionHead"}, indent=1) + "\n")
    print(f"wrote {out}: {len(tensors)} tensors (lerobot {lerobot.__version__})")


if __name__ == "__main__":
    main()
