"""A small byte-level BPE tokenizer in BART's layout (`tokenizer.json`), for X-VLA checkpoints made
here (tests, the embedded X-VLA): BART's special tokens at its ids (<s> 0, <pad> 1, </s> 2, <unk> 3),
its byte-level pre-tokenizer and its `<s> … </s>` post-processor, trained on the given texts."""

from __future__ import annotations

from pathlib import Path

SPECIAL = ["<s>", "<pad>", "</s>", "<unk>"]


def write_bart_tokenizer(out: str | Path, texts: list[str], vocab_size: int = 384) -> Path:
    """Train on `texts` and write `out/tokenizer.json` (atomically) → its path."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, special_tokens=SPECIAL,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(texts, trainer)
    tok.post_processor = processors.RobertaProcessing(("</s>", 2), ("<s>", 0))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "tokenizer.json.tmp"
    tok.save(str(tmp))
    tmp.replace(out / "tokenizer.json")
    return out / "tokenizer.json"
