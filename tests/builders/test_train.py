"""Training the embedded policy: DART demonstrations, the flow-matching loop, the export."""

from __future__ import annotations

import numpy as np
import torch

from builders.rollout import ExpertActor, run_episode
from builders.train import collect_demos, export_embedded, quantile_stats, train
from builders.workstation import StationConfig, run_expert_episode
from runtime.model import Pi05
from runtime.observation import Observation
from runtime.policy import EMBEDDED_CAMERAS, Bundle, DensePolicy, load_bundle
from runtime.preprocess import Normalizer, TinyTokenizer


def test_clean_demos_are_the_expert_episode_labelled_with_its_own_chunks():
    demos = collect_demos(["bottle_to_pad"], 1, chunk=10, image_size=16, noise=0.0)
    ep = run_episode(StationConfig(task="bottle_to_pad", image_size=16, cameras=EMBEDDED_CAMERAS), ExpertActor(),
                     seed=0, region=0, n_action_steps=1)
    assert len(demos.state) == len(ep.frames)
    assert np.array_equal(demos.state, np.stack([f.state for f in ep.frames]))
    assert np.array_equal(demos.actions[:, 0], np.stack([f.action for f in ep.frames]))
    assert np.array_equal(demos.actions[:-1, 1:], demos.actions[1:, :-1])  # each chunk is the rollout ahead


def test_noisy_demos_leave_the_clean_path_and_are_labelled_from_where_the_robot_is():
    clean = collect_demos(["stack_blocks"], 2, chunk=10, image_size=16, noise=0.0)
    noisy = collect_demos(["stack_blocks"], 2, chunk=10, image_size=16, noise=0.35)
    ok, n0 = run_expert_episode(StationConfig(task="stack_blocks", image_size=16, cameras=EMBEDDED_CAMERAS), seed=0, region=0)
    assert ok  # episode 0 is always clean, episode 1 is perturbed
    assert np.array_equal(clean.state[:n0], noisy.state[:n0])
    assert not np.allclose(clean.state[n0 : n0 + 20], noisy.state[n0 : n0 + 20])
    grip = noisy.actions[..., 13]  # the gripper is never perturbed: its targets stay fully open or closed
    assert set(np.unique(grip)) <= {0.0, 1.0}


def _tiny_setup(episodes: int):
    """A seeded tiny model, `episodes` bottle_to_pad demonstrations, their statistics and normaliser."""
    torch.manual_seed(0)
    model = Pi05.from_config("tiny", seed=0)
    demos = collect_demos(["bottle_to_pad"], episodes, model.cfg.chunk_size, model.cfg.vision.image_size)
    stats = {"observation.state": quantile_stats(demos.state), "action": quantile_stats(demos.actions)}
    return model, demos, stats, Normalizer(stats, {"observation.state": "QUANTILES", "action": "QUANTILES"})


def test_training_lowers_the_flow_loss_and_the_export_loads_as_a_policy(tmp_path):
    model, demos, stats, norm = _tiny_setup(2)
    result = train(model, demos, norm, TinyTokenizer.load(), steps=60, batch=16, lr=2e-3)
    assert np.mean(result.losses[-10:]) < 0.5 * np.mean(result.losses[:10])
    stats_t = {k: {s: torch.from_numpy(v) for s, v in d.items()} for k, d in stats.items()}
    out = export_embedded(model, stats_t, tmp_path / "policy", action_dim=14, state_dim=14, meta={"steps": 60})
    bundle = load_bundle(out)
    i = len(demos.state) // 2
    obs = Observation({c: demos.images[c][i] for c in EMBEDDED_CAMERAS}, demos.state[i], demos.instructions[0])
    actions = DensePolicy(bundle).infer(obs)["actions"]
    assert actions.shape == (10, 14) and np.all(np.isfinite(actions))
    # the exported files are the trained policy: weights, tokenizer and normaliser statistics
    in_memory = Bundle(model, TinyTokenizer.load(), norm, bundle.spec, action_dim=14)
    assert np.allclose(DensePolicy(in_memory).infer(obs)["actions"], actions, atol=1e-5)


def test_chunk_offsets_displace_the_arm_and_the_gripper_stays_unperturbed():
    # Step noise near zero: what moves the arm off the clean path is the per-chunk target offset alone.
    clean = collect_demos(["bottle_to_pad"], 2, chunk=10, image_size=16, noise=0.0)
    still = collect_demos(["bottle_to_pad"], 2, chunk=10, image_size=16, noise=1e-9, chunk_offset=0.0)
    moved = collect_demos(["bottle_to_pad"], 2, chunk=10, image_size=16, noise=1e-9, chunk_offset=0.2)
    ok, n0 = run_expert_episode(StationConfig(task="bottle_to_pad", image_size=16, cameras=EMBEDDED_CAMERAS), seed=0, region=0)
    n = min(len(clean.state), len(still.state)) - n0
    assert np.abs(still.state[n0 : n0 + n] - clean.state[n0 : n0 + n]).max() < 1e-6
    m = min(len(clean.state), len(moved.state)) - n0
    assert np.abs(moved.state[n0 : n0 + m, 7:11] - clean.state[n0 : n0 + m, 7:11]).max() > 0.05
    assert set(np.unique(moved.actions[..., 13])) <= {0.0, 1.0}  # gripper targets stay fully open or closed


def _short_run(steps: int, **kw):
    model, demos, _, norm = _tiny_setup(1)
    return train(model, demos, norm, TinyTokenizer.load(), steps=steps, batch=4, **kw)


def test_a_cut_run_is_the_start_of_the_uncut_one_and_counts_the_steps_it_ran():
    # stop_after repeats a run a time budget cut short: same schedule, same batches, same noise.
    full, cut = _short_run(8), _short_run(8, stop_after=5)
    assert cut.steps == len(cut.losses) == 5
    assert cut.losses == full.losses[:5]
    # A budget that runs out before the first step ran none (it used to report one).
    assert _short_run(8, time_budget_s=0.0).steps == 0
