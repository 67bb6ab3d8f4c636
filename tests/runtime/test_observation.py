"""Observations as robots send them: three key forms, HWC or CHW, any size, checked values."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import ObservationError
from runtime.observation import MAX_PROMPT_CHARS, Observation, ObservationSpec, fake_observation

SPEC = ObservationSpec(cameras=("cam_high", "cam_wrist"), image_size=56, state_dim=14)


def _frames(rng, h=48, w=64):
    return {c: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for c in SPEC.cameras}


def test_the_three_forms_give_the_same_observation(rng):
    images, state = _frames(rng), rng.normal(size=14).astype(np.float32)
    flat = {**{f"observation/images/{c}": im for c, im in images.items()}, "observation/state": state, "prompt": "go"}
    nested = {"images": {c: im.transpose(2, 0, 1) for c, im in images.items()}, "state": state, "prompt": "go"}  # CHW
    dotted = {**{f"observation.images.{c}": im for c, im in images.items()}, "observation.state": state, "task": "go"}
    got = [Observation.from_wire(d, SPEC) for d in (flat, nested, dotted)]
    for o in got:
        assert o.prompt == "go" and np.array_equal(o.state, state)
        for c in SPEC.cameras:  # native size kept, layout made HWC
            assert o.images[c].shape == (48, 64, 3) and np.array_equal(o.images[c], images[c])


@pytest.mark.parametrize("d, expect", [
    ({"images": {"cam_high": np.zeros((3, 8, 8), np.uint8)}, "state": np.zeros(14, np.float32), "prompt": "go"},
     r"lacks cameras \['images.cam_wrist'\]: it sent cameras \['cam_high'\], the model expects \['cam_high', 'cam_wrist'\]"),
    ({"observation.images.cam_high": np.zeros((8, 8, 3), np.uint8), "observation.state": np.zeros(14, np.float32)},
     r"lacks cameras \['observation.images.cam_wrist'\] and \['task'\]"),
    ({"observation/state": np.zeros(14, np.float32), "prompt": "go"},
     r"lacks cameras \['observation/images/cam_high', 'observation/images/cam_wrist'\]: it sent cameras \[\]"),
    ({"observation/images/cam_high": np.zeros((8, 8, 3), np.uint8), "observation/images/cam_wrist": np.zeros((8, 8, 3), np.uint8),
      "prompt": "go"}, r"missing keys \['observation/state'\]"),
])
def test_missing_keys_are_named_in_the_form_sent(d, expect):
    with pytest.raises(ObservationError, match=expect):
        Observation.from_wire(d, SPEC)


def test_a_camera_map_renames_what_the_client_sends_and_what_the_spec_lists(rng):
    spec = SPEC.with_camera_map({"front": "cam_high"})
    images = _frames(rng)
    sent = {"observation/images/front": images["cam_high"], "observation/images/cam_wrist": images["cam_wrist"],
            "observation/state": np.zeros(14, np.float32), "prompt": "go"}
    obs = Observation.from_wire(sent, spec)
    assert np.array_equal(obs.images["cam_high"], images["cam_high"]) and set(obs.images) == {"cam_high", "cam_wrist"}
    assert set(spec.as_dict()) >= {"observation/images/front", "observation/images/cam_wrist"}
    with pytest.raises(ObservationError, match=r"it sent cameras \['cam_high', 'cam_wrist'\], the model expects "
                                               r"\['front', 'cam_wrist'\].*--camera-map"):
        Observation.from_wire({**{f"observation/images/{c}": im for c, im in images.items()},
                               "observation/state": np.zeros(14, np.float32), "prompt": "go"}, spec)
    with pytest.raises(ValueError, match=r"checkpoint cameras \['top'\] the model lacks"):
        SPEC.with_camera_map({"front": "top"})
    with pytest.raises(ValueError, match="two robot cameras onto one"):
        SPEC.with_camera_map({"a": "cam_high", "b": "cam_high"})


def test_values_are_checked_after_the_cast_and_prompts_are_bounded(rng):
    base = {f"observation/images/{c}": im for c, im in _frames(rng).items()}
    huge = {**base, "observation/state": np.full(14, 1e300), "prompt": "go"}  # finite in float64, inf in float32
    with pytest.raises(ObservationError, match="NaN or inf"):
        Observation.from_wire(huge, SPEC)
    long = {**base, "observation/state": np.zeros(14, np.float32), "prompt": "x" * (MAX_PROMPT_CHARS + 1)}
    with pytest.raises(ObservationError, match=f"exceeds the {MAX_PROMPT_CHARS}-character limit"):
        Observation.from_wire(long, SPEC)
    four = {**base, "observation/images/cam_high": np.zeros((8, 8, 4), np.uint8),
            "observation/state": np.zeros(14, np.float32), "prompt": "go"}
    with pytest.raises(ObservationError, match=r"must be uint8 \[H, W, 3\] or \[3, H, W\], got uint8 \(8, 8, 4\)"):
        Observation.from_wire(four, SPEC)


def test_the_spec_says_any_size_and_either_layout():
    d = SPEC.as_dict()["observation/images/cam_high"]
    assert d["shape"] == [56, 56, 3] and d["any_size"] and d["layouts"] == ["HWC", "CHW"]


@pytest.mark.parametrize("h, w", [(1, 4096), (4096, 1), (1, 1)])
def test_frames_of_any_positive_size_are_resized_never_an_internal_error(h, w):
    """Issue 32: a 1×4096 frame resized to a height of 0 and the server answered "internal server error"."""
    import torch

    from runtime.policy import DensePolicy, embedded_bundle
    from runtime.xvla.preprocess import resize_with_pad

    b = embedded_bundle()
    out = DensePolicy(b).infer(fake_observation(b.spec, np.random.default_rng(0), size=(h, w)))
    assert np.isfinite(out["actions"]).all()
    assert resize_with_pad(torch.rand(1, 3, h, w), 32).shape == (1, 3, 32, 32)  # X-VLA's resize
