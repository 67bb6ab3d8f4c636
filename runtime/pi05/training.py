"""π0.5's training loss (builders/train.py drives it): LeRobot's flow-matching objective on demo frames."""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from runtime.pi05.preprocess import build_prompt, discretize_state, tokenize


def flow_loss(model, demos, normalizer, tokenizer, g, cameras) -> Callable:
    """idx → π0.5's flow loss on those frames (state in the prompt, actions padded to the model's width)."""
    cfg = model.cfg
    state_n = normalizer.normalize("observation.state", demos.state)  # not clipped: no LeRobot clips (runtime/preprocess.py)
    act_n = normalizer.normalize("action", demos.actions)
    pad = cfg.max_action_dim - act_n.shape[-1]
    bins = discretize_state(state_n, cfg.max_state_dim)
    prompts = [build_prompt(demos.instructions[t], b) for t, b in zip(demos.task, bins)]
    tokens, tmask = (torch.from_numpy(a) for a in tokenize(prompts, tokenizer, cfg.tokenizer_max_length))
    images = {c: torch.from_numpy(v) for c, v in demos.images.items()}
    actions = torch.from_numpy(np.pad(act_n, ((0, 0), (0, 0), (0, pad))))
    beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))

    def loss_of(idx):
        batch = len(idx)
        imgs = [images[c][idx].permute(0, 3, 1, 2).float() / 127.5 - 1.0 for c in cameras]
        img_masks = [torch.ones(batch, dtype=torch.bool) for _ in imgs]
        a = actions[idx]
        noise = torch.randn(a.shape, generator=g)
        time_ = beta.sample((batch,)) * 0.999 + 0.001
        return model.flow_loss(imgs, img_masks, tokens[idx], tmask[idx], a, noise, time_)[..., : act_n.shape[-1]].mean()
    return loss_of
