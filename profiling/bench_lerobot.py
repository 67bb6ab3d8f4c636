"""Parity with the LeRobot that wrote a checkpoint: `python -m profiling.bench lerobot`.

For each golden fixture LeRobot 0.6.1 wrote (tests/fixtures/lerobot06, made by tools/lerobot06/make_fixtures.py):
the version rMuscle tells from its files, whether the prompt tokens equal LeRobot's, the largest SigLIP-input
and robot-space chunk differences (fp32), and the chunk difference when rMuscle runs bf16 (against LeRobot's fp32
chunk: what bf16 itself costs). 0.5 rows are the 0.6.1 fixtures with their config edited to what 0.5.0 and
0.5.1 wrote (no 0.5 reference environment here: their inference is 0.6's, per LeRobot's source). The 0.4 row is
LeRobot 0.4.4 itself, in this environment: its prompt strings for in- and out-of-range states and its
`sample_actions` on the same inputs.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from profiling.timing import machine
from runtime.arrays import to_numpy

FIXTURES = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "lerobot06"


def _cases(name: str):
    from safetensors.numpy import load_file

    d = FIXTURES / name
    return json.loads((d / "golden.json").read_text()), load_file(str(d / "golden.safetensors"))


def _measure(ckpt: Path, info: dict, g: dict, family: str, dtype: str) -> dict:
    import torch

    from runtime.observation import Observation
    from runtime.policy import load_bundle, predict_chunk
    from runtime.family import family_named

    spec = family_named(family)
    opts = {"tokenizer": spec.tokenizer} | ({"config": spec.tiny_config} if spec.takes_config else {})
    bundle = load_bundle(ckpt, dtype=dtype, **opts)
    # π0.5's goldens also hold LeRobot's prompt tokens and SigLIP inputs, compared where they are
    staged = "0.tokens" in g
    tokens_equal, siglip, err = True, 0.0, 0.0
    for i, case in enumerate(info["cases"]):
        obs = Observation({c: g[f"{i}.frame.{c}"] for c in info["cameras"]}, g[f"{i}.state"], case["task"])
        if staged:
            from runtime.pi05.preprocess import prepare_inputs, prompt_tokens

            tok, mask = prompt_tokens(bundle, [obs.state], [obs.prompt])
            tokens_equal &= bool(np.array_equal(tok[0], g[f"{i}.tokens"]) and np.array_equal(mask[0], g[f"{i}.token_mask"]))
            inputs = prepare_inputs(bundle, [obs])
            siglip = max(siglip, *(float(np.abs(to_numpy(inputs.images[k][0]) - g[f"{i}.siglip.{c}"]).max())
                                   for k, c in enumerate(info["cameras"])))
        chunk = predict_chunk(bundle, obs, noise=torch.from_numpy(g[f"{i}.noise"])[None])
        err = max(err, float(np.abs(chunk - g[f"{i}.chunk"]).max()))
    f = bundle.format
    return {"version": f.version, "evidence": f.evidence, "relative_joints": sum(f.relative_joints or ()),
            "tokens_equal": tokens_equal if staged else None, "siglip_max_err": siglip if staged else None,
            "chunk_max_err": err, "cases": len(info["cases"])}


def as_written_by_05(d: Path, keep_relative: bool) -> None:
    """A 0.6.1 checkpoint's files as 0.5.1 (`keep_relative`) or 0.5.0 wrote them: no pretrained_revision, and
    for 0.5.0 no relative-action settings either."""
    conf = json.loads((d / "config.json").read_text())
    conf.pop("pretrained_revision")
    if not keep_relative:
        for k in ("use_relative_actions", "relative_exclude_joints", "action_feature_names"):
            conf.pop(k)
        for name in ("policy_preprocessor.json", "policy_postprocessor.json"):
            pipe = json.loads((d / name).read_text())
            pipe["steps"] = [s for s in pipe["steps"]
                             if s["registry_name"] not in ("relative_actions_processor", "absolute_actions_processor")]
            (d / name).write_text(json.dumps(pipe))
    (d / "config.json").write_text(json.dumps(conf))


def _lerobot_044() -> dict:
    """LeRobot 0.4.4 here: its prompt step's state bins (in range, below -1, above 1) and its sampler's chunk."""
    import torch

    from profiling.lerobot_ref import _import_pi05, build_policy
    from runtime.pi05.checkpoint import load_pi05
    from runtime.pi05.config import from_name
    from runtime.pi05.preprocess import discretize_state

    _import_pi05()
    from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep
    from lerobot.processor.core import TransitionKey

    cfg = from_name("tiny")
    states = torch.tensor([[0.3, -0.2, 0.9], [-1.4, 1.3, 0.2]])
    step = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=cfg.max_state_dim)
    out = step({TransitionKey.OBSERVATION: {"observation.state": states},
                TransitionKey.COMPLEMENTARY_DATA: {"task": ["t", "t"]}})
    theirs = [p.split("State: ")[1].split(";")[0] for p in out[TransitionKey.COMPLEMENTARY_DATA]["task"]]
    ours = [" ".join(map(str, b)) for b in discretize_state(to_numpy(states), cfg.max_state_dim)]
    policy = build_policy(cfg, seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        policy.save_pretrained(tmp)
        model, fmt = load_pi05(tmp, config="tiny")
    g = torch.Generator().manual_seed(1)
    s, L = cfg.vision.image_size, cfg.tokenizer_max_length
    images = [torch.rand(2, 3, s, s, generator=g) * 2 - 1 for _ in range(cfg.num_cameras)]
    img_masks = [torch.ones(2, dtype=torch.bool) for _ in images]
    tokens = torch.randint(0, cfg.vocab_size, (2, L), generator=g)
    masks = torch.arange(L)[None] < torch.tensor([[L // 2], [L // 2 + 3]])
    noise = torch.randn(2, cfg.chunk_size, cfg.max_action_dim, generator=g)
    with torch.no_grad():
        a = policy.model.sample_actions(images, img_masks, tokens, masks, noise=noise)
        b = model.sample_actions(images, img_masks, tokens, masks, noise=noise)
    return {"version": fmt.version, "evidence": fmt.evidence, "relative_joints": 0, "tokens_equal": theirs == ours,
            "siglip_max_err": None, "chunk_max_err": float((a - b).abs().max()), "cases": 2}


def run(quick: bool = False) -> dict:
    if not FIXTURES.is_dir():
        raise SystemExit(f"{FIXTURES} is missing: run from a checkout of the repository")
    rows: dict[str, dict] = {"0.4 π0.5 (LeRobot 0.4.4, live)": _lerobot_044()}
    names = sorted(p.name for p in FIXTURES.iterdir() if (p / "golden.json").is_file())
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            info, g = _cases(name)
            family = info["family"]
            label = f"0.6 {name}"
            rows[label] = _measure(FIXTURES / name / "checkpoint", info, g, family, "float32")
            if not quick:
                rows[label]["bf16_chunk_max_err"] = _measure(FIXTURES / name / "checkpoint", info, g, family,
                                                            "bfloat16")["chunk_max_err"]
            if name in ("pi05_abs_1arm", "pi05_rel_1arm"):  # π0.5's 0.5 configs differ from 0.6's
                d = Path(tmp) / name
                shutil.copytree(FIXTURES / name / "checkpoint", d)
                relative = info["relative"]
                as_written_by_05(d, keep_relative=relative)
                rows[f"0.5{'.1' if relative else '.0'} {name} (config as 0.5 wrote it)"] = _measure(d, info, g, family,
                                                                                                    "float32")
    return {"benchmark": "lerobot", "machine": machine(), "rows": rows,
            "dtype": "float32" if quick else "float32 (bf16_chunk_max_err: bfloat16)"}


def table(result: dict) -> list[tuple[str, str, str]]:
    out = []
    for label, r in result["rows"].items():
        tok = "n/a" if r["tokens_equal"] is None else ("equal" if r["tokens_equal"] else "DIFFER")
        bf16 = f", bf16 {r['bf16_chunk_max_err']:.2g}" if "bf16_chunk_max_err" in r else ""
        out.append((label, f"told {r['version']}; tokens {tok}; chunk max err {r['chunk_max_err']:.2g}{bf16}",
                    r["evidence"][:80]))
    return out
