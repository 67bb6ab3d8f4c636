"""Prompt, state bins, tokenizer, normaliser: against LeRobot's own processor code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from runtime.preprocess import Normalizer, load_normalizer
from runtime.pi05.preprocess import TinyTokenizer, build_prompt, discretize_state, tokenize


def test_state_bins_and_prompt_match_lerobot():
    import lerobot.utils.import_utils as iu

    iu._transformers_available = True
    from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
    from lerobot.processor.core import TransitionKey

    state = np.array([[-1.0, -0.999, 0.0, 0.3, 0.999, 1.0]], dtype=np.float32)
    step = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=8)
    out = step({TransitionKey.OBSERVATION: {"observation.state": torch.from_numpy(state)},
                TransitionKey.COMPLEMENTARY_DATA: {"task": ["move_the bottle\n"]}})
    ours = build_prompt("move_the bottle\n", discretize_state(state, 8)[0])
    assert out[TransitionKey.COMPLEMENTARY_DATA]["task"][0] == ours
    assert ours.startswith("Task: move the bottle, State: 0 0 128 166 255 255 128 128;\nAction: ")


def test_tiny_tokenizer_is_deterministic_and_padded():
    tok = TinyTokenizer.load()
    ids = tok.encode("Task: move the bottle, State: 0 17 255;\nAction: ")
    assert ids[0] == tok.bos_id and ids == tok.encode("Task: move the bottle, State: 0 17 255;\nAction: ")
    assert all(0 <= i < tok.vocab_size for i in ids + tok.encode("zebra quokka"))
    tokens, mask = tokenize(["a b c", "state"], tok, 6)
    assert tokens.shape == (2, 6) and mask.tolist() == [[1, 1, 1, 1, 0, 0], [1, 1, 0, 0, 0, 0]]
    assert tokens[1, 2:].tolist() == [tok.pad_id] * 4


@pytest.mark.parametrize("mode", ["MEAN_STD", "MIN_MAX", "QUANTILES"])
def test_normalizer_matches_lerobot_and_reads_its_files(tmp_path, mode):
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.processor import NormalizerProcessorStep, PolicyProcessorPipeline

    rng = np.random.default_rng(0)
    stats = {"observation.state": {"mean": rng.normal(size=4), "std": rng.uniform(0.5, 2, 4), "min": -rng.uniform(1, 2, 4),
                                   "max": rng.uniform(1, 2, 4), "q01": -rng.uniform(0.5, 1, 4), "q99": rng.uniform(0.5, 1, 4)}}
    stats = {k: {s: v.astype(np.float32) for s, v in d.items()} for k, d in stats.items()}
    features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(4,))}
    step = NormalizerProcessorStep(features=features, norm_map={FeatureType.STATE: NormalizationMode[mode]}, stats=stats)
    PolicyProcessorPipeline(steps=[step], name="policy_preprocessor").save_pretrained(tmp_path)
    conf = {"input_features": {"observation.state": {"type": "STATE", "shape": [4]}},
            "normalization_mapping": {"STATE": mode}}
    norm = load_normalizer(tmp_path, conf)
    x = rng.normal(size=(3, 4)).astype(np.float32)
    theirs = step._normalize_observation({"observation.state": torch.from_numpy(x)}, inverse=False)["observation.state"]
    assert np.allclose(norm.normalize("observation.state", x), theirs.numpy(), atol=1e-6)
    assert np.allclose(norm.unnormalize("observation.state", norm.normalize("observation.state", x)), x, atol=1e-5)


def test_identity_normalizer_passes_through():
    x = np.arange(3, dtype=np.float32)
    assert np.array_equal(Normalizer.identity().normalize("action", x), x)


def test_resize_with_pad_matches_lerobots_pi05_preprocessing():
    """Frames of any size reach SigLIP as LeRobot's pi05 makes them (its padding quirk included)."""
    from profiling.lerobot_ref import build_policy
    from runtime.pi05.config import from_name
    from runtime.pi05.preprocess import image_batch

    cfg = from_name("tiny")
    policy = build_policy(cfg, seed=0)
    rng = np.random.default_rng(0)
    for h, w in ((48, 64), (64, 40), (56, 56), (120, 160)):
        frames = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(2)]
        batch = {f"observation.images.cam{i}": torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float() / 255.0
                 for i in range(cfg.num_cameras)}
        theirs, _ = policy._preprocess_images(batch)
        ours = image_batch(frames, cfg.vision.image_size)
        assert ours.shape == theirs[0].shape == (2, 3, 56, 56)
        assert (ours - theirs[0]).abs().max().item() < 1e-6, (h, w)
    padded = image_batch([np.zeros((48, 64, 3), np.uint8)], 56)
    assert padded[0, :, 0].max().item() == -3.0  # LeRobot pads with -1 before ×2−1


def _export(tmp_path, **kw):
    from runtime.pi05.checkpoint import export_checkpoint
    from runtime.pi05.model import Pi05

    return export_checkpoint(Pi05.from_config("tiny", seed=3), tmp_path / "ckpt", action_dim=14, state_dim=14, **kw)


def test_a_checkpoint_without_a_tokenizer_is_refused_unless_one_is_given(tmp_path):
    from runtime.errors import CheckpointError
    from runtime.policy import load_bundle
    from runtime.pi05.family import TINY_TOKENIZER

    ckpt = _export(tmp_path)
    with pytest.raises(CheckpointError, match=r"holds no tokenizer .* pass --tokenizer PATH"):
        load_bundle(ckpt)
    assert load_bundle(ckpt, tokenizer=TINY_TOKENIZER).tokenizer.vocab_size == 1024
    big = tmp_path / "big.json"
    big.write_text(TINY_TOKENIZER.read_text().replace('"vocab_size": 1024', '"vocab_size": 4096'))
    with pytest.raises(CheckpointError, match=r"has 4096 ids, the model's vocabulary 1024"):
        load_bundle(ckpt, tokenizer=big)


def test_normalisation_without_statistics_is_refused(tmp_path):
    import json

    from runtime.errors import CheckpointError
    from runtime.policy import load_bundle
    from runtime.pi05.family import TINY_TOKENIZER

    ckpt = _export(tmp_path, tokenizer=TINY_TOKENIZER)  # no statistics: the config says IDENTITY
    assert load_bundle(ckpt).normalizer.stats == {}
    conf = json.loads((ckpt / "config.json").read_text())
    conf["normalization_mapping"] = {"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "MEAN_STD"}
    (ckpt / "config.json").write_text(json.dumps(conf))
    with pytest.raises(CheckpointError, match=r"normalises observation.state \(QUANTILES: q01, q99\); "
                                              r"action \(MEAN_STD: mean, std\) but the checkpoint holds no such"):
        load_bundle(ckpt)


def test_missing_embedded_weights_are_a_broken_install(tmp_path, monkeypatch):
    import runtime.policy as policy
    from runtime.errors import CheckpointError

    from runtime.pi05.family import FAMILY

    monkeypatch.setattr(FAMILY, "embedded_dir", tmp_path)
    with pytest.raises(CheckpointError, match="the embedded policy's weights are missing .* reinstall rMuscle"):
        policy.embedded_bundle()
