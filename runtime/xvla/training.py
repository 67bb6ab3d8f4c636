"""X-VLA's training loss (builders/train.py drives it): its action space's loss on demo frames."""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from runtime.xvla.preprocess import image_input, proprio_input, tokenize_prompts


def flow_loss(model, demos, normalizer, tokenizer, g, cameras) -> Callable:
    """idx → X-VLA's loss on those frames, its inputs made as `runtime.xvla.preprocess.xvla_inputs` makes them at
    deploy (BART tokens of the instruction, ImageNet-normalised views, normalised padded proprio, domain 0)."""
    cfg = model.cfg
    ids = tokenize_prompts(tokenizer, demos.instructions, cfg.tokenizer_max_length)[torch.from_numpy(demos.task)]
    state_n = normalizer.normalize("observation.state", demos.state).astype(np.float32)
    proprio = proprio_input(cfg, torch.from_numpy(state_n))
    actions = torch.from_numpy(normalizer.normalize("action", demos.actions).astype(np.float32))  # [N, C, 14]
    images = {c: torch.from_numpy(v) for c, v in demos.images.items()}

    def loss_of(idx):
        batch = len(idx)
        views, mask = image_input(cfg, [images[c][idx] for c in cameras])
        a = actions[idx]
        t = (torch.rand(1, generator=g) + torch.arange(batch) / batch) % (1 - 1e-5)  # X-VLA's stratified draw
        noise = torch.randn(a.shape, generator=g)
        terms = model.loss(ids[idx], views, mask, torch.zeros(batch, dtype=torch.long), proprio[idx], a, t, noise)
        return sum(terms.values())
    return loss_of
