"""GR00T N1.6's model inputs (runtime/groot/preprocess.py): the chat template rendered and the prompt encoded as
transformers renders and encodes them, pixels normalised as transformers' fast image processors do, Eagle's size
rule and both of Isaac-GR00T's eval transforms, and the whole observation → inputs → tiny GrootN16 call."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from builders.groot_tokenizer import SPECIAL, TEMPLATE
from runtime.errors import CheckpointError, ObservationError
from runtime.groot.preprocess import GrootPreprocessor, ImageSettings, eval_transform, render_chat, smart_resize


def eagle_tokenizer(where):
    """A small byte-level BPE with Eagle's special tokens, saved as tokenizer.json + tokenizer_config.json."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    corpus = ["pick up the apple and place it in the bowl", "open the drawer", "user assistant image 1 2 3"]
    tok.train_from_iterator(corpus, trainers.BpeTrainer(vocab_size=320, special_tokens=SPECIAL, show_progress=False,
                                                        initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    where.mkdir(parents=True, exist_ok=True)
    tok.save(str(where / "tokenizer.json"))
    (where / "tokenizer_config.json").write_text(json.dumps({"chat_template": TEMPLATE, "eos_token": "<|im_end|>",
                                                             "pad_token": "<|endoftext|>"}))
    return tok


def checkpoint(tmp_path, **image_kw):
    kwargs = {"modality_configs": {"my_arm": {
        "video": {"delta_indices": [0], "modality_keys": ["front", "wrist"]},
        "state": {"delta_indices": [0], "modality_keys": ["arm"]},
        "action": {"delta_indices": list(range(4)), "modality_keys": ["arm"]}}},
        "max_state_dim": 8, "max_action_dim": 8, "formalize_language": True, "use_albumentations": True,
        "shortest_image_edge": 64, "crop_fraction": 0.95, **image_kw}
    (tmp_path / "processor_config.json").write_text(json.dumps({"processor_kwargs": kwargs}))
    st = {"min": [-1.0, -1.0], "max": [1.0, 1.0], "mean": [0.0, 0.0], "std": [1.0, 1.0]}
    (tmp_path / "statistics.json").write_text(json.dumps({"my_arm": {"state": {"arm": st}, "action": {"arm": st}}}))
    (tmp_path / "embodiment_id.json").write_text(json.dumps({"my_arm": 1}))
    return tmp_path


def frame(h, w, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def test_the_template_renders_and_the_prompt_encodes_as_transformers_does(tmp_path):
    from transformers import PreTrainedTokenizerFast

    eagle_tokenizer(tmp_path)
    hf = PreTrainedTokenizerFast(tokenizer_file=str(tmp_path / "tokenizer.json"), chat_template=TEMPLATE,
                                 eos_token="<|im_end|>", pad_token="<|endoftext|>")
    conv = [{"role": "user", "content": [{"type": "text", "text": "pick up the apple"}, {"type": "image"},
                                         {"type": "image"}]}]
    ours = render_chat(TEMPLATE, conv, {"eos_token": "<|im_end|>", "pad_token": "<|endoftext|>"})
    assert ours == hf.apply_chat_template(conv, tokenize=False, add_generation_prompt=False)
    assert ours == "<|im_start|>user\npick up the apple<image-1><image-2><|im_end|>\n"
    pre = GrootPreprocessor.from_dir(checkpoint(tmp_path))
    seen = pre.frames([frame(100, 160), frame(100, 160, 1)])
    text = pre.prompt("Pick up the Apple!", seen)
    assert text.startswith("<|im_start|>user\npick up the apple<image 1><img><IMG_CONTEXT>")
    assert text.count("<IMG_CONTEXT>") == 2 * 8 and text.count("<img>") == 2  # 56×112 each: 8 tokens
    assert pre.tokenizer.encode(text).ids == hf(text)["input_ids"]


def test_eagle_size_rule_and_the_two_eval_transforms():
    assert smart_resize(256, 256) == (252, 252)  # 81 tokens: 252² / 28²
    assert smart_resize(480, 640) == (476, 644)
    assert smart_resize(20, 20) == (56, 56)  # at least 4 · 28² pixels
    assert smart_resize(5000, 5000)[0] * smart_resize(5000, 5000)[1] <= 4096 * 28 * 28
    with pytest.raises(ObservationError, match="more than 200:1"):
        smart_resize(2, 500)
    # albumentations: smallest side 100 → 64 (160 → 102), 95 % centre crop (60 × 96), smallest side back to 64
    alb = ImageSettings(True, None, None, 64, 0.95)
    assert eval_transform(frame(100, 160), alb).shape == (64, 102, 3)
    # torchvision: letterboxed to 160², resized to 64², centre crop 60², resized to 64²
    tv = ImageSettings(False, (64, 64), (60, 60), None, None)
    out = eval_transform(frame(100, 160), tv)
    assert out.shape == (64, 64, 3) and out.dtype == np.uint8
    bars = eval_transform(np.full((100, 160, 3), 255, np.uint8), tv)
    assert bars[0, 32].max() < 60 and bars[32, 32].min() == 255  # black bars above, the image in the middle


def test_pixels_are_normalised_as_transformers_fast_image_processors_do(tmp_path):
    from transformers import SiglipImageProcessorFast

    eagle_tokenizer(tmp_path)
    pre = GrootPreprocessor.from_dir(checkpoint(tmp_path))
    state = np.array([0.5, -0.5])
    inputs = pre([frame(100, 160), frame(100, 160, 1)], "open the drawer", state, "my_arm")
    seen = pre.frames([frame(100, 160), frame(100, 160, 1)])
    theirs = SiglipImageProcessorFast(do_resize=False, image_mean=[0.5] * 3, image_std=[0.5] * 3)(
        [torch.from_numpy(np.array(f)).permute(2, 0, 1) for f in seen], return_tensors="pt")["pixel_values"]
    assert torch.equal(inputs.images, theirs)
    assert inputs.images.shape == (2, 3, 56, 112) and inputs.embodiment_id.tolist() == [1]
    np.testing.assert_allclose(inputs.state[0, 0].numpy(), [0.5, -0.5, 0, 0, 0, 0, 0, 0])


def test_an_observation_runs_through_a_tiny_groot(tmp_path):
    from runtime.groot.config import groot_config
    from runtime.groot.model import GrootN16

    tok = eagle_tokenizer(tmp_path)
    pre = GrootPreprocessor.from_dir(checkpoint(tmp_path))
    cfg = groot_config("groot_tiny").replace(patch_size=14, vocab_size=tok.get_vocab_size())
    model = GrootN16.from_config(cfg, image_token_index=pre.image_token_id)
    inputs = pre([frame(100, 160), frame(90, 150, 1)], "open the drawer", np.zeros(2), "my_arm")
    with torch.inference_mode():
        features, image_mask = model.backbone(inputs.input_ids, inputs.attention_mask, inputs.images)
    assert int(image_mask.sum()) == 2 * 8 and features.shape == (1, inputs.input_ids.shape[1], cfg.backbone_embedding_dim)
    noise = torch.randn(1, cfg.action_horizon, cfg.max_action_dim, generator=torch.Generator().manual_seed(0))
    out = model.get_action(inputs.input_ids, inputs.attention_mask, inputs.images, inputs.state, inputs.embodiment_id,
                           noise)
    actions = pre.processor.actions("my_arm", out[0].numpy(), pre.processor.split_state("my_arm", np.zeros(2)))
    assert actions.shape == (4, 2) and np.isfinite(actions).all() and np.abs(actions).max() <= 1.0  # within [min, max]


def test_what_the_inputs_cannot_be_made_from_is_refused(tmp_path):
    with pytest.raises(CheckpointError, match="processor_config.json is missing"):
        GrootPreprocessor.from_dir(tmp_path)
    checkpoint(tmp_path)
    with pytest.raises(CheckpointError, match="tokenizer.json is missing: .*pass --tokenizer DIR, Eagle-Block2A-2B-v2"):
        GrootPreprocessor.from_dir(tmp_path)
    eagle_tokenizer(tmp_path / "eagle")
    (tmp_path / "eagle" / "tokenizer_config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="holds no chat template"):
        GrootPreprocessor.from_dir(tmp_path, tokenizer=tmp_path / "eagle")
    (tmp_path / "eagle" / "chat_template.jinja").write_text(TEMPLATE)
    pre = GrootPreprocessor.from_dir(tmp_path, tokenizer=tmp_path / "eagle")
    with pytest.raises(ObservationError, match="sees 2 cameras \\(front, wrist\\), the observation has 1"):
        pre([frame(100, 160)], "open", np.zeros(2), "my_arm")
    with pytest.raises(ObservationError, match="differ in size"):
        pre([frame(100, 160), frame(160, 100)], "open", np.zeros(2), "my_arm")
    checkpoint(tmp_path, use_albumentations=False)
    with pytest.raises(CheckpointError, match="no image_target_size/image_crop_size"):
        GrootPreprocessor.from_dir(tmp_path, tokenizer=tmp_path / "eagle")
