"""Parity with LeRobot 0.6.1 itself, on golden fixtures its own code wrote (tools/lerobot06/make_fixtures.py):
tiny π0.5 checkpoints saved by its `save_pretrained`, and the tokens, SigLIP inputs and robot-space chunks
its preprocessor → `predict_action_chunk(noise)` → postprocessor gave. And: which LeRobot wrote a
checkpoint is told from its files, or refused naming `--lerobot-version`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from profiling.bench_lerobot import as_written_by_05
from runtime.errors import CheckpointError
from runtime.observation import Observation
from runtime.policy import load_bundle, predict_chunk
from runtime.pi05.preprocess import prepare_inputs, prompt_tokens
from runtime.pi05.family import TINY_TOKENIZER
from runtime.xvla.family import XVLA_TOKENIZER

FIXTURES = Path(__file__).parents[1] / "fixtures" / "lerobot06"
NAMES = sorted(p.name for p in FIXTURES.iterdir() if (p / "golden.json").is_file() and p.name.startswith("pi05"))


def _fixture(name):
    d = FIXTURES / name
    return json.loads((d / "golden.json").read_text()), load_file(str(d / "golden.safetensors"))


def _obs(info, g, i):
    return Observation({c: g[f"{i}.frame.{c}"] for c in info["cameras"]}, g[f"{i}.state"], info["cases"][i]["task"])


@pytest.fixture(scope="module", params=NAMES)
def fixture(request):
    info, g = _fixture(request.param)
    return request.param, info, g, load_bundle(FIXTURES / request.param / "checkpoint", config="tiny",
                                               tokenizer=TINY_TOKENIZER)


def test_the_fixtures_cover_what_users_train():
    kinds = {(_fixture(n)[0]["relative"], _fixture(n)[0]["arms"]) for n in NAMES}
    assert {(False, 1), (True, 1), (True, 2)} <= kinds
    assert all(_fixture(n)[0]["lerobot"] == "0.6.1" for n in NAMES)
    assert any(any(c["outside_quantiles"] for c in _fixture(n)[0]["cases"]) for n in NAMES)


def test_prompt_tokens_equal_lerobot_06s_exactly(fixture):
    _, info, g, bundle = fixture
    for i in range(len(info["cases"])):
        obs = _obs(info, g, i)
        tokens, mask = prompt_tokens(bundle, [obs.state], [obs.prompt])
        np.testing.assert_array_equal(tokens[0], g[f"{i}.tokens"])
        np.testing.assert_array_equal(mask[0], g[f"{i}.token_mask"])


def test_siglip_inputs_equal_lerobot_06s(fixture):
    """Native, non-square frames resized with 0.6's padding (0 in [0, 1]: -1 at SigLIP's input)."""
    _, info, g, bundle = fixture
    for i in range(len(info["cases"])):
        inputs = prepare_inputs(bundle, [_obs(info, g, i)])
        for k, cam in enumerate(info["cameras"]):
            np.testing.assert_allclose(inputs.images[k][0].numpy(), g[f"{i}.siglip.{cam}"], atol=1e-6, rtol=0)


def test_robot_space_chunks_match_lerobot_06_within_1e_4(fixture):
    """The whole path, relative joints made absolute with the call's state included, a state outside the
    dataset's quantiles included (LeRobot bins it unclipped)."""
    _, info, g, bundle = fixture
    for i in range(len(info["cases"])):
        chunk = predict_chunk(bundle, _obs(info, g, i), noise=torch.from_numpy(g[f"{i}.noise"])[None])
        assert chunk.shape == g[f"{i}.chunk"].shape == (bundle.cfg.chunk_size, bundle.action_dim)
        np.testing.assert_allclose(chunk, g[f"{i}.chunk"], atol=1e-4, rtol=0)


def test_predict_chunk_takes_lerobots_own_observation_dict(fixture):
    _, info, g, bundle = fixture
    wire = {f"observation.images.{c}": g[f"0.frame.{c}"] for c in info["cameras"]}
    wire.update({"observation.state": g["0.state"], "task": info["cases"][0]["task"]})
    chunk = predict_chunk(bundle, wire, noise=g["0.noise"][None])
    np.testing.assert_allclose(chunk, g["0.chunk"], atol=1e-4, rtol=0)


def test_the_bundle_names_each_06_difference(fixture):
    name, info, _, bundle = fixture
    f = bundle.format
    assert (f.version, f.state_prompt, f.pad_value, f.vision_fp32, f.embedding) == ("0.6", "unpadded", 0.0, True,
                                                                                  "embed_tokens")
    if info["relative"]:  # every joint but the grippers, as `relative_exclude_joints: ["gripper"]` says
        assert f.relative_joints == tuple(("gripper" not in n) for n in _names(name))
    else:
        assert f.relative_joints is None


def _names(name):
    pre = json.loads((FIXTURES / name / "checkpoint" / "policy_preprocessor.json").read_text())
    step = next(s for s in pre["steps"] if s["registry_name"] == "relative_actions_processor")
    return step["config"]["action_names"]


def test_bf16_keeps_the_vision_tower_fp32_as_06_does():
    info, g = _fixture("pi05_abs_1arm")
    bundle = load_bundle(FIXTURES / "pi05_abs_1arm" / "checkpoint", config="tiny", tokenizer=TINY_TOKENIZER,
                         dtype="bfloat16")
    m = bundle.model
    assert m.vision.layers[0].mlp.fc1.weight.dtype == torch.float32 and m.projector.weight.dtype == torch.float32
    assert m.vlm_layers[0].ffn.gate_proj.weight.dtype == torch.bfloat16
    chunk = predict_chunk(bundle, _obs(info, g, 0), noise=torch.from_numpy(g["0.noise"])[None])
    assert np.isfinite(chunk).all() and np.abs(chunk - g["0.chunk"]).max() < 0.1  # bf16 rounding, not another path


# ----------------------------------------------------------------------------- which LeRobot
def _copy(tmp_path, name="pi05_abs_1arm"):
    d = tmp_path / name
    shutil.copytree(FIXTURES / name / "checkpoint", d)
    return d


def test_a_051_checkpoint_is_told_by_its_config(tmp_path):
    d = _copy(tmp_path, "pi05_rel_1arm")
    as_written_by_05(d, keep_relative=True)
    b = load_bundle(d, config="tiny", tokenizer=TINY_TOKENIZER)
    assert b.format.version == "0.5" and b.format.relative_joints is not None


def test_a_050_checkpoint_is_told_by_its_untied_embeddings(tmp_path):
    """0.5.0 wrote 0.4's config keys; transformers 5 saved embed_tokens apart from lm_head."""
    d = _copy(tmp_path)
    as_written_by_05(d, keep_relative=False)
    b = load_bundle(d, config="tiny", tokenizer=TINY_TOKENIZER)
    assert (b.format.version, b.format.state_prompt, b.format.embedding) == ("0.5", "unpadded", "embed_tokens")


def test_files_that_contradict_each_other_are_refused_naming_the_flag(tmp_path):
    """A 0.6 config beside lm_head alone (transformers 4's tied save): refused in one line, and the flag settles it."""
    from safetensors.torch import load_file as load_pt, save_file

    d = _copy(tmp_path)
    t = load_pt(str(d / "model.safetensors"))
    t.pop("model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight")
    save_file(t, str(d / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"its files disagree .*pass --lerobot-version 0\.4\|0\.5\|0\.6") as e:
        load_bundle(d, config="tiny", tokenizer=TINY_TOKENIZER)
    assert "\n" not in str(e.value)
    b = load_bundle(d, config="tiny", tokenizer=TINY_TOKENIZER, lerobot_version="0.6")
    assert b.format.version == "0.6" and b.format.embedding == "lm_head"
    assert b.format.evidence.startswith("--lerobot-version 0.6")


def test_tied_embeddings_without_any_other_signal_are_refused(tmp_path):
    """embed_tokens equal to lm_head, no 0.5.1/0.6 keys, no rMuscle marker: 0.4 and 0.5.0 (VLM frozen) save it alike."""
    from safetensors.torch import load_file as load_pt, save_file

    d = _copy(tmp_path)
    as_written_by_05(d, keep_relative=False)
    t = load_pt(str(d / "model.safetensors"))
    t["model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"] = \
        t["model.paligemma_with_expert.paligemma.lm_head.weight"].clone()
    save_file(t, str(d / "model.safetensors"))
    with pytest.raises(CheckpointError, match=r"its files do not say .*tied.*pass --lerobot-version"):
        load_bundle(d, config="tiny", tokenizer=TINY_TOKENIZER)
    b = load_bundle(d, config="tiny", tokenizer=TINY_TOKENIZER, lerobot_version="0.4")
    assert (b.format.state_prompt, b.format.pad_value, b.format.vision_fp32) == ("padded", -1.0, False)


def test_a_bad_lerobot_version_is_bad_input(tmp_path):
    from runtime.errors import BadInputError

    with pytest.raises(BadInputError, match="choose one of 0.4, 0.5, 0.6"):
        load_bundle(_copy(tmp_path), config="tiny", tokenizer=TINY_TOKENIZER, lerobot_version="0.7")


def test_lerobot_044s_own_save_and_our_export_are_04(tmp_path):
    from profiling.lerobot_ref import build_policy
    from runtime.pi05.checkpoint import load_pi05
    from runtime.pi05.config import from_name

    build_policy(from_name("tiny"), seed=0).save_pretrained(tmp_path / "lr044")
    _, f = load_pi05(tmp_path / "lr044", config="tiny")
    assert (f.version, f.state_prompt, f.pad_value, f.vision_fp32, f.embedding) == ("0.4", "padded", -1.0, False, "lm_head")
    assert load_bundle("embedded").format.version == "0.4"


def test_a_state_below_the_quantiles_gets_lerobot_044s_bin_too():
    """No LeRobot clips the normalised state before binning: 0.4.4's own step gives bin -1 below -1."""
    from profiling.lerobot_ref import _import_pi05
    from runtime.pi05.preprocess import discretize_state

    _import_pi05()
    from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
    from lerobot.processor.core import TransitionKey

    state = torch.tensor([[-1.4, 1.3, 0.2]])
    step = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=8)
    out = step({TransitionKey.OBSERVATION: {"observation.state": state}, TransitionKey.COMPLEMENTARY_DATA: {"task": ["t"]}})
    theirs = out[TransitionKey.COMPLEMENTARY_DATA]["task"][0].split("State: ")[1].split(";")[0]
    assert theirs == " ".join(map(str, discretize_state(state.numpy(), 8)[0])) and theirs.startswith("-1 255")


# ----------------------------------------------------------------------------- X-VLA
def test_an_xvla_saved_by_061_loads_from_its_native_keys_and_matches(tmp_path):
    """0.6.1 saves Florence-2 in transformers' native layout (image_projection transposed); ours is the vendored one.
    Both load: the native one against 0.6.1's own chunks, and the same model exported in the vendored layout again."""
    from runtime.xvla.checkpoint import export_xvla_checkpoint

    info, g = _fixture("xvla")
    bundle = load_bundle(FIXTURES / "xvla" / "checkpoint", tokenizer=XVLA_TOKENIZER)
    assert (bundle.format.version, bundle.format.key_layout) == ("0.6", "native-florence2")
    chunks = []
    for i in range(len(info["cases"])):
        chunk = predict_chunk(bundle, _obs(info, g, i), noise=torch.from_numpy(g[f"{i}.noise"])[None])
        np.testing.assert_allclose(chunk, g[f"{i}.chunk"], atol=1e-4, rtol=0)
        chunks.append(chunk)
    src = FIXTURES / "xvla" / "checkpoint"
    fresh = load_bundle(src, tokenizer=XVLA_TOKENIZER)  # a model that ran carries the cache wrappers' names
    out = export_xvla_checkpoint(fresh.model, tmp_path / "vendored", state_dim=bundle.spec.state_dim,
                                 cameras=bundle.spec.cameras)
    for f in [src / "config.json", *src.glob("policy_*")]:  # only the weights file's layout differs
        shutil.copy(f, out / f.name)
    again = load_bundle(out, tokenizer=XVLA_TOKENIZER)
    assert again.format.key_layout == "vendored-florence2"
    for i, chunk in enumerate(chunks):
        np.testing.assert_allclose(predict_chunk(again, _obs(info, g, i), noise=torch.from_numpy(g[f"{i}.noise"])[None]),
                                   chunk, atol=1e-6, rtol=0)
