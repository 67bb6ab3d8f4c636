"""Native X-VLA against LeRobot 0.4.4's own XVLAPolicy at tiny sizes, stage by stage, through
our checkpoint loader; export back to LeRobot; strict-load errors; the tokenizer rule."""

from __future__ import annotations

import json

import pytest
import torch

from profiling.lerobot_ref import build_xvla_policy, load_xvla_policy
from runtime.errors import CheckpointError
from runtime.xvla.model import XVLA
from runtime.xvla.checkpoint import export_xvla_checkpoint
from runtime.xvla.preprocess import load_bart_tokenizer, tokenize_prompts
from runtime.xvla.config import xvla_config

TOL = 1e-4
MODES = ("auto", "ee6d", "so101_bimanual")


def xvla_inputs(cfg, batch: int = 2, seed: int = 1):
    """Random call inputs: ImageNet-scale images, view 1 of sample 1 masked out, distinct domains."""
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    ids = torch.randint(0, cfg.florence["vocab_size"], (batch, cfg.tokenizer_max_length), generator=g)
    images = torch.randn(batch, cfg.num_image_views, 3, s, s, generator=g)
    mask = torch.ones(batch, cfg.num_image_views, dtype=torch.bool)
    if batch > 1:
        mask[1, 1] = False
    domain = torch.arange(batch) % cfg.num_domains
    proprio = torch.randn(batch, cfg.max_state_dim, generator=g)
    return ids, images, mask, domain, proprio


@pytest.fixture(scope="module", params=MODES)
def pair(request, tmp_path_factory):
    cfg = xvla_config("xvla_tiny").replace(action_mode=request.param)
    if request.param != "auto":  # their pre-processing zeroes gripper channels 9/19 (5/11) of proprio too
        cfg = cfg.replace(max_state_dim=20)
    policy = build_xvla_policy(cfg, seed=0)  # every parameter randomised, biases and soft prompts included
    d = tmp_path_factory.mktemp(f"xvla_{request.param}")
    policy.save_pretrained(d)  # LeRobot's own save code
    return cfg, policy, XVLA.from_checkpoint(d), d


def _diff(a, b) -> float:
    return (a - b).abs().max().item()


def test_image_features_and_encoder_output_match(pair):
    cfg, policy, ours, _ = pair
    ids, images, mask, *_ = xvla_inputs(cfg)
    with torch.no_grad():
        theirs_img = policy.model.vlm._encode_image(images[:, 0])
        mine_img = ours.vlm._encode_image(images[:, 0])
        theirs = policy.model.forward_vlm(ids, images, mask)
        mine = ours.encode(ids, images, mask)
    assert _diff(theirs_img, mine_img) < TOL
    assert mine.vlm_features.shape[1] == theirs_img.shape[1] + cfg.tokenizer_max_length
    assert _diff(theirs["vlm_features"], mine.vlm_features) < TOL
    assert _diff(theirs["aux_visual_inputs"], mine.aux_visual_inputs) < TOL
    assert mine.aux_visual_inputs[1].abs().max() == 0  # the masked view contributes zero tokens


def test_one_transformer_step_matches(pair):
    cfg, policy, ours, _ = pair
    ids, images, mask, domain, proprio = xvla_inputs(cfg)
    g = torch.Generator().manual_seed(3)
    x_t = torch.randn(2, cfg.chunk_size, ours.dim_action, generator=g)
    t = torch.tensor([0.7, 0.2])
    with torch.no_grad():
        enc = policy.model.forward_vlm(ids, images, mask)
        theirs = policy.model.transformer(domain_id=domain, action_with_noise=x_t, proprio=proprio, t=t, **enc)
        ctx = ours.encode(ids, images, mask)
        mine = ours.transformer(ours.transformer.project_context(ctx, domain), x_t, proprio, t, domain)
    assert _diff(theirs, mine) < TOL
    assert _diff(mine[0], mine[1]) > 1e-3  # domains, inputs and t differ per sample


def test_generate_actions_match_with_fixed_and_drawn_noise(pair):
    cfg, policy, ours, _ = pair
    inputs = xvla_inputs(cfg)
    with torch.no_grad():
        torch.manual_seed(5)
        theirs = policy.model.generate_actions(*inputs, steps=cfg.num_steps)
        torch.manual_seed(5)
        x1 = torch.randn(2, cfg.chunk_size, ours.dim_action)
        fixed = ours.generate_actions(*inputs, noise=x1)
        torch.manual_seed(5)
        drawn = ours.generate_actions(*inputs)
        other = ours.generate_actions(*inputs, noise=torch.randn(2, cfg.chunk_size, ours.dim_action))
    real = {"auto": cfg.action_dim, "ee6d": 20, "so101_bimanual": 12}[cfg.action_mode]
    assert theirs.shape == fixed.shape == (2, cfg.chunk_size, real)
    assert _diff(theirs, fixed) < TOL and _diff(theirs, drawn) < TOL
    assert _diff(fixed, other) > 1e-3  # the noise matters, so the comparison is not vacuous


def test_dense_loop_is_bit_identical_to_lerobots(pair):
    """The step-invariant rows (context, soft prompts and block 0's heads of them) computed once per call
    change no bit of the chunk: batch 2 and batch 1 as the server calls it."""
    cfg, policy, ours, _ = pair
    inputs = xvla_inputs(cfg)
    for batch in (2, 1):
        call = [t[:batch] for t in inputs]
        with torch.no_grad():
            torch.manual_seed(5)
            theirs = policy.model.generate_actions(*call, steps=cfg.num_steps)
            torch.manual_seed(5)
            mine = ours.generate_actions(*call)
        assert torch.equal(theirs, mine), (batch, _diff(theirs, mine))


def test_training_loss_matches(pair):
    cfg, policy, ours, _ = pair
    inputs = xvla_inputs(cfg)
    action = torch.randn(2, cfg.chunk_size, ours.dim_action, generator=torch.Generator().manual_seed(9))
    if cfg.action_mode in ("ee6d", "so101_bimanual"):  # BCE gripper targets live in [0, 1]
        action = action.sigmoid()
    with torch.no_grad():
        torch.manual_seed(7)
        theirs = policy.model(*inputs, action=action)
        torch.manual_seed(7)
        mine = ours.loss(*inputs, action=action)
    assert set(theirs) == set(mine)
    for k in theirs:
        assert abs(theirs[k].item() - mine[k].item()) < TOL * max(1.0, abs(theirs[k].item())), k


def test_export_loads_strictly_in_lerobot_and_acts_the_same(pair, tmp_path):
    cfg, _, ours, _ = pair
    export_xvla_checkpoint(ours, tmp_path / "ours")
    back = load_xvla_policy(tmp_path / "ours")  # strict=True inside LeRobot's loader
    inputs = xvla_inputs(cfg)
    with torch.no_grad():
        torch.manual_seed(4)
        mine = ours.generate_actions(*inputs)
        torch.manual_seed(4)
        theirs = back.model.generate_actions(*inputs, steps=back.config.num_denoising_steps)
    assert _diff(mine, theirs) < TOL
    again = XVLA.from_checkpoint(tmp_path / "ours").cfg
    assert again.replace(name=cfg.name) == ours.cfg.replace(name=cfg.name)  # every size survives the round trip


def test_checkpoint_errors_name_the_file_and_fix(pair, tmp_path):
    from safetensors.torch import load_file, save_file

    cfg, _, ours, d = pair
    bad = tmp_path / "bad"
    export_xvla_checkpoint(ours, bad)
    w = load_file(str(bad / "model.safetensors"))
    w.pop("model.transformer.blocks.0.mlp.fc1.weight")
    w["model.transformer.norm.weight"] = torch.zeros(3)
    w["model.extra.weight"] = torch.zeros(1)
    save_file(w, str(bad / "model.safetensors"))
    with pytest.raises(CheckpointError) as e:
        XVLA.from_checkpoint(bad)
    msg = str(e.value)
    assert "model.safetensors" in msg and "missing keys: transformer.blocks.0.mlp.fc1.weight" in msg
    assert "unexpected keys: extra.weight" in msg and "transformer.norm.weight (expected (32,), got (3,))" in msg
    conf = json.loads((bad / "config.json").read_text())
    (bad / "config.json").write_text(json.dumps({**conf, "type": "pi05"}))
    with pytest.raises(CheckpointError, match="describes π0.5, not X-VLA; load it with runtime.policy.load_bundle"):
        XVLA.from_checkpoint(bad)
    with pytest.raises(CheckpointError, match="config.json is missing"):
        XVLA.from_checkpoint(tmp_path / "nowhere")


def test_pi05_loader_refuses_an_xvla_checkpoint_naming_the_family(pair):
    from runtime.pi05.model import Pi05

    _, _, _, d = pair
    with pytest.raises(CheckpointError, match="X-VLA checkpoint, not π0.5: every rmuscle command runs it as --model DIR"):
        Pi05.from_checkpoint(d)


def test_tokenizer_from_vocab_and_merges_pads_to_max_length(tmp_path):
    vocab = {"<s>": 0, "<pad>": 1, "</s>": 2, "<unk>": 3, "p": 4, "i": 5, "c": 6, "k": 7, "Ġ": 8, "pi": 9, "ck": 10, "pick": 11}
    (tmp_path / "vocab.json").write_text(json.dumps(vocab))
    (tmp_path / "merges.txt").write_text("#version: 0.2\np i\nc k\npi ck\n")
    tok = load_bart_tokenizer(tmp_path)
    ids = tokenize_prompts(tok, ["pick"], max_length=6)
    assert ids.tolist() == [[0, 11, 2, 1, 1, 1]]  # <s> pick </s>, right-padded with <pad>
    with pytest.raises(CheckpointError, match="--tokenizer PATH"):
        load_bart_tokenizer(tmp_path / "missing")


def test_bf16_model_stays_near_fp32():
    cfg = xvla_config("xvla_tiny")
    m32 = XVLA.from_config(cfg, seed=0)
    m16 = XVLA.from_config(cfg, seed=0).to_precision("bfloat16")
    inputs = xvla_inputs(cfg)
    x1 = torch.randn(2, cfg.chunk_size, m32.dim_action, generator=torch.Generator().manual_seed(2))
    a32 = m32.generate_actions(*inputs, noise=x1)
    a16 = m16.generate_actions(*inputs, noise=x1)
    assert a16.dtype == torch.bfloat16
    assert _diff(a32, a16.float()) < 0.05 * max(1.0, a32.abs().max().item())


def test_from_config_is_deterministic_and_finite():
    """LeRobot's Florence-2 leaves `image_projection` uninitialised (torch.empty); ours must not."""
    a, b = (XVLA.from_config("xvla_tiny", seed=0) for _ in range(2))
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.isfinite(p).all() and torch.equal(p, q), name
    assert a.vlm.image_projection.abs().max() < 5


def _tiny_bart(path):
    words = ["pick", "the", "cup", "put", "on", "plate"]
    vocab = {"<s>": 0, "<pad>": 1, "</s>": 2, "<unk>": 3, "Ġ": 4}
    merges = []
    for w in words:  # byte-level BPE: every letter, then merge each word left to right (Ġ marks a leading space)
        for piece in (w, "Ġ" + w):
            for ch in piece:
                vocab.setdefault(ch, len(vocab))
            cur = piece[0]
            for ch in piece[1:]:
                merges.append(f"{cur} {ch}")
                cur += ch
                vocab.setdefault(cur, len(vocab))
    (path / "vocab.json").write_text(json.dumps(vocab))
    (path / "merges.txt").write_text("#version: 0.2\n" + "\n".join(dict.fromkeys(merges)) + "\n")
    return load_bart_tokenizer(path)


def test_robot_observation_to_actions_matches_lerobots_own_pipeline(tmp_path, monkeypatch):
    """Camera frames at their native size, a raw state and a prompt, through LeRobot's X-VLA
    pre-processor steps and XVLAPolicy.predict_action_chunk, against ours."""
    import numpy as np
    from lerobot.processor import AddBatchDimensionProcessorStep, PolicyProcessorPipeline, TokenizerProcessorStep
    from lerobot.processor import tokenizer_processor

    # its transformers check misses the transformers-openpi fork (read once, at import); given a tokenizer
    # object it needs nothing else from transformers
    monkeypatch.setattr(tokenizer_processor, "_transformers_available", True)

    from runtime.xvla.preprocess import image_input, proprio_input
    from lerobot.policies.xvla.processor_xvla import (XVLAAddDomainIdProcessorStep, XVLAImageNetNormalizeProcessorStep,
                                                      XVLAImageToFloatProcessorStep)

    cfg = xvla_config("xvla_tiny")
    tok = _tiny_bart(tmp_path)
    policy = build_xvla_policy(cfg, seed=0)
    policy.save_pretrained(tmp_path / "ckpt")
    ours = XVLA.from_checkpoint(tmp_path / "ckpt")
    pre = PolicyProcessorPipeline(steps=[
        AddBatchDimensionProcessorStep(),
        TokenizerProcessorStep(tokenizer=tok, max_length=cfg.tokenizer_max_length, padding="max_length", padding_side="right"),
        XVLAImageToFloatProcessorStep(), XVLAImageNetNormalizeProcessorStep(), XVLAAddDomainIdProcessorStep(domain_id=2)])
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 80, 3), dtype=np.uint8) for _ in range(cfg.num_image_views)]  # not square
    state = rng.normal(size=cfg.max_state_dim - 2).astype(np.float32)  # shorter than max_state_dim: padded
    raw = {f"observation.images.cam{i}": torch.from_numpy(f).permute(2, 0, 1).float() for i, f in enumerate(frames)}
    raw["observation.state"] = torch.from_numpy(state)
    raw["task"] = "pick the cup"
    batch = pre(raw)
    ids = tokenize_prompts(tok, ["pick the cup"], cfg.tokenizer_max_length)
    assert torch.equal(batch["observation.language.tokens"], ids)
    images, mask = image_input(cfg, [torch.from_numpy(f)[None] for f in frames])
    proprio = proprio_input(cfg, torch.from_numpy(state)[None])
    with torch.no_grad():
        torch.manual_seed(5)
        theirs = policy.predict_action_chunk(batch)
        torch.manual_seed(5)
        mine = ours.generate_actions(ids, images, mask, torch.tensor([2]), proprio)
    assert theirs.shape == mine.shape == (1, cfg.chunk_size, cfg.action_dim)
    assert _diff(theirs, mine) < TOL
    one_view, one_mask = image_input(cfg, [torch.from_numpy(frames[0])[None], None])  # a camera missing
    assert one_mask.tolist() == [[True, False]] and one_view[0, 1].abs().max() == 0
