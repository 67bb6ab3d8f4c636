"""Prompt, state bins, tokenizer, normaliser: against LeRobot's own processor code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from runtime.preprocess import (Normalizer, TinyTokenizer, build_prompt, discretize_state, load_normalizer,
                                tokenize)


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
