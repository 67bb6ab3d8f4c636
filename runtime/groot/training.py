"""GR00T N1.6's training loss (builders/train.py drives it): Isaac-GR00T's flow-matching loss on demo frames, their
inputs made as the checkpoint's processor makes them at deploy (runtime.groot.preprocess)."""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from runtime.groot.processor import action_targets


def flow_loss(model, demos, pre, g, cameras) -> Callable:
    """idx → the loss on those frames. `pre` is a GrootPreprocessor with one embodiment (the checkpoint's, or one made
    from the demos' statistics). Each task's prompt is rendered once; a batch's prompts are right-padded (a causal
    prefix never attends to what follows it, and padded keys are masked in the head). t follows Isaac-GR00T's draw:
    s ~ Beta(1.5, 1), t = (1 − s)·0.999."""
    from runtime.groot.family import sole_embodiment

    proc = pre.processor
    tag = sole_embodiment(proc, "the training processor")
    cfg = model.cfg
    Hc, A, width = cfg.action_horizon, cfg.max_action_dim, proc.embodiment(tag).action_dim
    groups = [proc.split_state(tag, s) for s in demos.state]
    state = torch.from_numpy(np.stack([proc.state(tag, gr) for gr in groups]))[:, None]  # [N, 1, Ds]
    rows = min(Hc, demos.actions.shape[1])
    target = torch.zeros(len(demos.state), Hc, A)
    target[:, :rows] = torch.from_numpy(np.stack([action_targets(proc, tag, a[:rows], gr)
                                                  for a, gr in zip(demos.actions, groups)]))
    mask = torch.zeros(1, Hc, A)
    mask[:, :rows, :width] = 1
    prompts: dict[int, tuple[list[int], list]] = {}  # task → (token ids, the frames' size it was rendered for)
    emb = torch.tensor([proc.embodiment(tag).index])

    def one(i: int):
        frames = pre.frames([demos.images[c][i] for c in cameras])
        task = int(demos.task[i])
        if task not in prompts:
            prompts[task] = pre.tokenizer.encode(pre.prompt(demos.instructions[task], frames)).ids
        return prompts[task], frames

    def loss_of(idx):
        made = [one(int(i)) for i in idx]
        n = max(len(ids) for ids, _ in made)
        ids = torch.zeros(len(made), n, dtype=torch.long)
        att = torch.zeros(len(made), n, dtype=torch.bool)
        for r, (t, _) in enumerate(made):
            ids[r, :len(t)], att[r, :len(t)] = torch.tensor(t), True
        pixels = torch.from_numpy(np.stack([f for _, fr in made for f in fr])).permute(0, 3, 1, 2).float()
        features, image_mask = model.backbone(ids, att, (pixels - 127.5) / 127.5)
        s = torch.rand(len(made), generator=g) ** (1 / 1.5)  # Beta(1.5, 1) by its inverse CDF, seeded
        noise = torch.randn(len(made), Hc, A, generator=g)
        return model.action_head.flow_loss(features, image_mask, att, state[idx], emb.expand(len(made)), target[idx],
                                           mask.expand(len(made), -1, -1), (1 - s) * 0.999, noise)
    return loss_of
