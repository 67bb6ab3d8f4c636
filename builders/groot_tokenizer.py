"""A small byte-level BPE tokenizer in Eagle-Block2A-2B-v2's layout, for GR00T N1.6 checkpoints made here (tests,
`rmuscle new-checkpoint --family groot`): Eagle's special tokens (<|im_start|>, <|im_end|>, <img>, </img>,
<IMG_CONTEXT>, <|endoftext|>), a byte-level pre-tokenizer, and a Qwen-style chat template that numbers the images as
Eagle's does (<image-1>, <image-2>, …), trained on the given texts. Eagle's own tokenizer (151k entries) is not in
the package; a trained checkpoint brings it, or `--tokenizer DIR` names it."""

from __future__ import annotations

import json
from pathlib import Path

SPECIAL = ["<|im_start|>", "<|im_end|>", "<img>", "</img>", "<IMG_CONTEXT>", "<|endoftext|>"]
TEMPLATE = ("{%- set image_count = namespace(value=0) -%}"
            "{%- for message in messages -%}<|im_start|>{{ message['role'] }}\n"
            "{% for content in message['content'] %}{% if content['type'] == 'image' %}"
            "{% set image_count.value = image_count.value + 1 %}<image-{{ image_count.value }}>"
            "{% elif content['type'] == 'text' %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
            "{% endfor -%}{%- if add_generation_prompt %}<|im_start|>assistant\n{% endif -%}")


def write_eagle_tokenizer(out: str | Path, texts: list[str], vocab_size: int = 384) -> Path:
    """Train on `texts` (and the template's words) and write `out/tokenizer.json` and `out/tokenizer_config.json`
    (atomically) → `out`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=SPECIAL, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tok.train_from_iterator([*texts, "user assistant image 1 2 3 4"], trainer)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tok.save(str(out / "tokenizer.json.tmp"))
    (out / "tokenizer.json.tmp").replace(out / "tokenizer.json")
    conf = {"chat_template": TEMPLATE, "eos_token": "<|im_end|>", "pad_token": "<|endoftext|>",
            "model_max_length": 4096}
    (out / "tokenizer_config.json.tmp").write_text(json.dumps(conf, indent=1) + "\n")
    (out / "tokenizer_config.json.tmp").replace(out / "tokenizer_config.json")
    return out


def main() -> None:
    """Regenerate runtime/assets/groot_tokenizer from the synthetic workstation's and Meta-World's instructions."""
    from builders.workstation import TASKS
    from runtime.groot.family import GROOT_TOKENIZER

    from builders.metaworld_station import instruction, task_names

    texts = [t.instruction for t in TASKS.values()] + [instruction(n) for n in task_names()]
    write_eagle_tokenizer(GROOT_TOKENIZER, texts)


if __name__ == "__main__":
    main()
