"""GR00T's action head against LeRobot 0.6.1's N1.7 head, on a golden fixture its own code wrote
(tools/lerobot06/make_groot_fixture.py, in the 0.6.1 reference environment): N1.7 keeps N1.6's AlternateVLDiT block
structure, AdaLN, time buckets, per-embodiment projections and Euler loop, so with its weights loaded key for key
our head gives its outputs, block by block and for the whole 4-step call."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from runtime.groot.model import GrootActionHead

FIXTURE = Path(__file__).parents[1] / "fixtures" / "lerobot06" / "groot_n17"
TOL = 1e-5


@pytest.fixture(scope="module")
def golden():
    g = load_file(str(FIXTURE / "golden.safetensors"))
    head = GrootActionHead.from_config(json.loads((FIXTURE / "golden.json").read_text())["config"])
    theirs = {k.removeprefix("head."): v for k, v in g.items() if k.startswith("head.")}
    head.load_state_dict(theirs, strict=True)  # LeRobot's N1.7 head names its tensors as ours, every one
    return head, g


def test_each_dit_block_and_the_time_encoder_give_lerobot_061s(golden):
    head, g = golden
    assert json.loads((FIXTURE / "golden.json").read_text())["lerobot"] == "0.6.1"
    dit = head.model
    with torch.no_grad():
        temb = dit.timestep_encoder(g["t"])
        assert (temb - g["temb"]).abs().max() < TOL
        ctx = dit.context(head.vlln(g["vl"]), g["image_mask"], g["attention_mask"])
        for i, block in enumerate(dit.transformer_blocks):
            got = block(g["x"], temb) if ctx[i] is None else block(g["x"], temb, ctx[i][:2], ctx[i][2])
            assert (got - g[f"block{i}"]).abs().max() < TOL, i
        assert (dit(g["x"], g["t"], ctx) - g["dit"]).abs().max() < TOL


def test_projections_and_the_whole_four_step_call_give_lerobot_061s(golden):
    head, g = golden
    with torch.no_grad():
        assert (head.state_encoder(g["state"], g["ids"]) - g["state_features"]).abs().max() < TOL
        assert (head.action_encoder(g["a"], g["t"], g["ids"]) - g["action_features"]).abs().max() < TOL
        got = head.get_action(g["vl"], g["image_mask"], g["attention_mask"], g["state"], g["ids"], g["noise"])
    assert got.shape == g["actions"].shape and (got - g["actions"]).abs().max() < TOL
