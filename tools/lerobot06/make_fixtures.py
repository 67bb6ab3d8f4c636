"""Golden fixtures from LeRobot 0.6.1 itself: tiny checkpoints built and saved by its own classes, and the
robot-space chunks its own inference path gives for seeded observations with fixed noise.

Runs only in the reference environment (tools/lerobot06/setup DIR), never in the user's install:

    tools/lerobot06/setup /work/lr06
    /work/lr06/bin/python tools/lerobot06/make_fixtures.py tests/fixtures/lerobot06

Each fixture directory holds the checkpoint exactly as `lerobot-train` writes it (`config.json`,
`model.safetensors`, `policy_{pre,post}processor*`) under `checkpoint/`, and `golden.safetensors`: the raw
observation (uint8 frames at native size, state, task in golden.json), the noise, the prompt tokens and mask
LeRobot's preprocessor made, the SigLIP inputs its `_preprocess_images` made, and the chunk before and after
its postprocessor (robot units).

Two things in LeRobot stand in the way at tiny sizes, as for our 0.4.4 parity (profiling/lerobot_ref.py):
`modeling_pi05` hard-codes PaliGemma's sizes (patched while the policy is built), and its tokenizer step asks
the hub for PaliGemma's tokenizer (answered locally with our tiny vocabulary as a transformers fast tokenizer
whose ids equal `runtime.preprocess.TinyTokenizer`'s; checked on every prompt).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))  # our config, tokenizer and the size patch of profiling/lerobot_ref.py (no model of ours runs)

from runtime.pi05.config import from_name
from runtime.pi05.preprocess import TINY_TOKENIZER, TinyTokenizer

warnings.filterwarnings("ignore")
TASKS = ("pick up the red cube", "put the cube in the bin")


# ----------------------------------------------------------------------------- tokenizer
def fast_tokenizer(tasks: tuple[str, ...]):
    """Our tiny vocabulary as a PreTrainedTokenizerFast: its pieces, plus each word of `tasks` at the id
    TinyTokenizer hashes it to (a word-level model cannot hash)."""
    from tokenizers import Regex, Tokenizer, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    tiny = TinyTokenizer.load(TINY_TOKENIZER)
    vocab = dict(tiny.pieces)
    for text in tasks:
        for word in tiny._split.findall(text.lower()):
            vocab.setdefault(word, tiny.encode(word)[1])
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Split(Regex(r"\d+|[a-z]+|[^\sa-z\d]|\n"), behavior="removed", invert=True)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", tiny.bos_id)])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", bos_token="<bos>", unk_token="<unk>",
                                   eos_token="<eos>")
    return fast, tiny


@contextlib.contextmanager
def answering_hub(name: str, tokenizer):
    """TokenizerProcessorStep's one hub call (`AutoTokenizer.from_pretrained(name)`) answered with `tokenizer`."""
    from lerobot.processor import tokenizer_processor as tp

    saved = tp.AutoTokenizer

    class _Auto:
        @staticmethod
        def from_pretrained(asked, *a, **k):
            assert asked == name, asked
            return tokenizer

    tp.AutoTokenizer = _Auto
    try:
        yield tokenizer
    finally:
        tp.AutoTokenizer = saved


def local_tokenizer(tasks):
    """PaliGemma's tokenizer, as π0.5's processor asks for it: the tiny fast tokenizer."""
    return answering_hub("google/paligemma-3b-pt-224", fast_tokenizer(tasks)[0])


# ----------------------------------------------------------------------------- π0.5 at tiny sizes
def patched_sizes(cfg):
    """0.6.1's `modeling_pi05` at our sizes (the same patch as our 0.4.4 reference, 0.6.1's class names)."""
    from lerobot.policies.pi05 import modeling_pi05 as mp

    from profiling.lerobot_ref import patched_pi05_sizes

    return patched_pi05_sizes(cfg, mp, ("PaliGemmaForConditionalGenerationWithPiGemma", "PiGemmaForCausalLM"))


def arm_names(arms: int) -> list[str]:
    side = ["left_", "right_"] if arms == 2 else [""]
    return [f"{s}{j}.pos" for s in side for j in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex",
                                                   "wrist_roll", "waist", "gripper")]


def stats(dim: int, gen: torch.Generator, scale: float) -> dict[str, torch.Tensor]:
    lo = -scale * (1 + torch.rand(dim, generator=gen))
    hi = scale * (1 + torch.rand(dim, generator=gen))
    mean, std = (lo + hi) / 2, (hi - lo) / 4
    return {"q01": lo, "q99": hi, "min": lo * 1.2, "max": hi * 1.2, "mean": mean, "std": std,
            "q10": lo * 0.8, "q50": mean, "q90": hi * 0.8, "count": torch.tensor([100.0])}


def build_pi05(name: str, out: Path, *, relative: bool, arms: int, cameras: dict[str, tuple[int, int]], seed: int):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05 import PI05Config, PI05Policy
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors

    cfg = from_name("tiny")
    names = arm_names(arms)
    dim = len(names)
    inputs = {f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, h, w))
              for c, (h, w) in cameras.items()}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(dim,))
    conf = PI05Config(
        input_features=inputs, output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(dim,))},
        chunk_size=cfg.chunk_size, n_action_steps=cfg.chunk_size, max_state_dim=cfg.max_state_dim,
        max_action_dim=cfg.max_action_dim, num_inference_steps=cfg.num_steps,
        image_resolution=(cfg.vision.image_size, cfg.vision.image_size), tokenizer_max_length=cfg.tokenizer_max_length,
        dtype="float32", device="cpu", use_relative_actions=relative, action_feature_names=names if relative else None,
    )
    with patched_sizes(cfg):
        policy = PI05Policy(conf)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # every parameter randomised: LeRobot zero-inits norms and adaRMS
        for _, p in sorted(policy.named_parameters()):
            p.copy_(torch.randn(p.shape, generator=gen) * (0.5 / max(1, p.shape[-1]) ** 0.5))
    policy.eval()
    ds_stats = {"observation.state": stats(dim, gen, 1.0), "action": stats(dim, gen, 0.3 if relative else 1.0)}
    ckpt = out / "checkpoint"
    with local_tokenizer(TASKS):
        pre, post = make_pi05_pre_post_processors(conf, dataset_stats=ds_stats)
        policy.save_pretrained(ckpt)  # LeRobot's own writers, as lerobot-train's checkpoint step calls them
        pre.save_pretrained(ckpt)
        post.save_pretrained(ckpt)
    return cfg, names, ds_stats


def run_pi05(out: Path, cfg, names, ds_stats, cameras, seed: int) -> dict:
    """LeRobot 0.6.1's inference path on the saved directory: from_pretrained → preprocessor →
    predict_action_chunk(noise) → postprocessor, on seeded observations (one state outside the quantiles)."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.pi05 import PI05Policy

    ckpt = out / "checkpoint"
    with patched_sizes(cfg):
        policy = PI05Policy.from_pretrained(str(ckpt), local_files_only=True).eval()
    with local_tokenizer(TASKS) as fast:  # LeRobot's own loader: it re-pairs the relative/absolute steps
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    _, tiny = fast_tokenizer(TASKS)
    gen = torch.Generator().manual_seed(seed + 1)
    lo, hi = ds_stats["observation.state"]["q01"], ds_stats["observation.state"]["q99"]
    golden, cases = {}, []
    for i in range(3):
        frames = {c: torch.randint(0, 256, (h, w, 3), generator=gen, dtype=torch.uint8) for c, (h, w) in cameras.items()}
        u = torch.rand(len(names), generator=gen)
        state = lo + (hi - lo) * u
        if i == 2:  # outside the dataset's quantiles: above on one joint, below on another
            state[0], state[1] = hi[0] + 0.7 * (hi[0] - lo[0]), lo[1] - 0.6 * (hi[1] - lo[1])
        task = TASKS[i % len(TASKS)]
        batch = {f"observation.images.{c}": f.permute(2, 0, 1).float()[None] / 255.0 for c, f in frames.items()}
        batch["observation.state"] = state[None].float()
        batch["task"] = [task]
        noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=gen)
        with torch.no_grad():
            proc = pre(batch)
            images, _ = policy._preprocess_images(proc)
            model_chunk = policy.predict_action_chunk(proc, noise=noise.clone())
            robot = post(model_chunk)
        tokens = proc["observation.language.tokens"][0]
        prompt = fast.decode(tokens[proc["observation.language.attention_mask"][0].bool()])
        # the stand-in tokenizer must give TinyTokenizer's ids, or the fixture would test the tokenizer
        ours = tiny.encode(prompt_text(proc))[: cfg.tokenizer_max_length]
        assert tokens[: len(ours)].tolist() == ours, (prompt, tokens.tolist(), ours)
        for c, f in frames.items():
            golden[f"{i}.frame.{c}"] = f.numpy()
        for c, img in zip(cameras, images):
            golden[f"{i}.siglip.{c}"] = img[0].numpy()
        golden[f"{i}.state"] = state.float().numpy()
        golden[f"{i}.noise"] = noise[0].numpy()
        golden[f"{i}.tokens"] = tokens.numpy()
        golden[f"{i}.token_mask"] = proc["observation.language.attention_mask"][0].bool().numpy()
        golden[f"{i}.model_chunk"] = model_chunk[0].float().numpy()
        golden[f"{i}.chunk"] = robot[0].float().numpy()
        cases.append({"task": task, "prompt": prompt_text(proc), "outside_quantiles": i == 2})
    _save_golden(out, golden)
    return {"cases": cases}


def prompt_text(proc) -> str:
    return proc["task"][0]


def _save_golden(out: Path, golden: dict) -> None:
    from safetensors.numpy import save_file

    save_file({k: np.ascontiguousarray(v) for k, v in golden.items()}, str(out / "golden.safetensors"))


# ----------------------------------------------------------------------------- X-VLA
def xvla_tokenizer():
    """Our shipped BART-layout tokenizer (runtime/assets/xvla_tokenizer) as the hub's `facebook/bart-large`."""
    from transformers import PreTrainedTokenizerFast

    from runtime.xvla.family import XVLA_TOKENIZER

    return PreTrainedTokenizerFast(tokenizer_file=str(XVLA_TOKENIZER), bos_token="<s>", eos_token="</s>",
                                   pad_token="<pad>", unk_token="<unk>", mask_token="<mask>")


def local_bart():
    return answering_hub("facebook/bart-large", xvla_tokenizer())


def build_run_xvla(out: Path, conf_json: Path, cameras: dict[str, tuple[int, int]], seed: int) -> dict:
    """LeRobot 0.6.1's XVLAPolicy from our tiny X-VLA's config.json (the vendored Florence-2 config format existing
    X-VLA checkpoints carry), randomised, saved with its own writers (native Florence-2 key layout), then run."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.xvla import XVLAConfig, XVLAPolicy
    from lerobot.policies.xvla.processor_xvla import make_xvla_pre_post_processors

    conf = json.loads(conf_json.read_text())
    feats = lambda d: {k: PolicyFeature(type=FeatureType[f["type"]], shape=tuple(f["shape"])) for k, f in d.items()}  # noqa: E731
    kwargs = {k: v for k, v in conf.items() if k not in ("type", "input_features", "output_features",
                                                          "normalization_mapping", "resize_imgs_with_padding")}
    lconf = XVLAConfig(input_features=feats(conf["input_features"]), output_features=feats(conf["output_features"]),
                       resize_imgs_with_padding=tuple(conf["resize_imgs_with_padding"]), **kwargs)
    torch.manual_seed(seed)
    policy = XVLAPolicy(lconf)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():  # as profiling/lerobot_ref.build_xvla_policy: biases and DomainAware biases start at zero
        for _, p in sorted(policy.named_parameters()):
            if p.dtype.is_floating_point:
                p.copy_(torch.randn(p.shape, generator=gen) * (1.0 / max(1, p.shape[-1]) ** 0.5))
        for m in policy.modules():
            if isinstance(m, torch.nn.LayerNorm):
                m.weight.add_(1.0)
    policy.eval()
    dim = conf["output_features"]["action"]["shape"][0]
    sdim = conf["input_features"]["observation.state"]["shape"][0]
    ds_stats = {"observation.state": stats(sdim, gen, 1.0), "action": stats(dim, gen, 1.0)}
    ckpt = out / "checkpoint"
    with local_bart():
        pre, post = make_xvla_pre_post_processors(lconf, dataset_stats=ds_stats)
        policy.save_pretrained(ckpt)
        pre.save_pretrained(ckpt)
        post.save_pretrained(ckpt)
        policy = XVLAPolicy.from_pretrained(str(ckpt), local_files_only=True).eval()
        pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    golden, cases = {}, []
    g = torch.Generator().manual_seed(seed + 1)
    lo, hi = ds_stats["observation.state"]["q01"], ds_stats["observation.state"]["q99"]
    for i in range(2):
        frames = {c: torch.randint(0, 256, (h, w, 3), generator=g, dtype=torch.uint8) for c, (h, w) in cameras.items()}
        state = lo + (hi - lo) * torch.rand(sdim, generator=g)
        task = TASKS[i % len(TASKS)]
        batch = {f"observation.images.{c}": f.permute(2, 0, 1).float()[None] for c, f in frames.items()}
        batch["observation.state"] = state[None].float()
        batch["task"] = [task]
        with torch.no_grad():
            proc = pre(batch)
            torch.manual_seed(1000 + i)  # generate_actions draws its noise first: the same draw is the noise
            noise = torch.randn(1, lconf.chunk_size, policy.model.dim_action)
            torch.manual_seed(1000 + i)
            robot = post(policy.predict_action_chunk(proc))
        for c, f in frames.items():
            golden[f"{i}.frame.{c}"] = f.numpy()
        golden[f"{i}.state"] = state.float().numpy()
        golden[f"{i}.noise"] = noise[0].numpy()
        golden[f"{i}.tokens"] = proc["observation.language.tokens"][0].numpy()
        golden[f"{i}.chunk"] = robot[0].float().numpy()
        cases.append({"task": task})
    _save_golden(out, golden)
    return {"cases": cases}


# ----------------------------------------------------------------------------- main
PI05_FIXTURES = {
    # name: relative, arms, cameras {name: (h, w)}
    "pi05_abs_1arm": (False, 1, {"front": (96, 128)}),
    "pi05_rel_1arm": (True, 1, {"front": (96, 128)}),
    "pi05_rel_2arm": (True, 2, {"front": (96, 128), "wrist": (64, 48)}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--xvla-config", type=Path, default=Path(__file__).parent / "xvla_tiny_config.json",
                    help="our tiny X-VLA's config.json; the default was written in the main venv by "
                         "runtime.xvla.lerobot_xvla_config(xvla_config('xvla_tiny'), 7, ('front',))")
    args = ap.parse_args()
    from importlib.metadata import version

    torch.set_num_threads(2)
    for k, (name, (relative, arms, cams)) in enumerate(PI05_FIXTURES.items()):
        if args.only and name not in args.only:
            continue
        out = args.out / name
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        cfg, names, ds_stats = build_pi05(name, out, relative=relative, arms=arms, cameras=cams, seed=100 + k)
        info = run_pi05(out, cfg, names, ds_stats, cams, seed=100 + k)
        info.update(family="pi05", config="tiny", lerobot=version("lerobot"), transformers=version("transformers"),
                    torch=torch.__version__, relative=relative, arms=arms, cameras={c: list(s) for c, s in cams.items()})
        (out / "golden.json").write_text(json.dumps(info, indent=2) + "\n")
        print(f"{name}: {len(info['cases'])} cases → {out}")
    if not args.only or "xvla" in args.only:
        from importlib.metadata import version

        out = args.out / "xvla"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        cams = {"front": (96, 128)}
        info = build_run_xvla(out, args.xvla_config, cams, seed=200)
        info.update(family="xvla", lerobot=version("lerobot"), transformers=version("transformers"),
                    torch=torch.__version__, relative=False, arms=1, cameras={c: list(s) for c, s in cams.items()})
        (out / "golden.json").write_text(json.dumps(info, indent=2) + "\n")
        print(f"xvla: {len(info['cases'])} cases → {out}")


if __name__ == "__main__":
    main()
