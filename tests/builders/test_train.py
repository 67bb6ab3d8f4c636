"""Training the embedded policy: DART demonstrations, the flow-matching loop, the export."""

from __future__ import annotations

import numpy as np
import torch

from builders.rollout import ExpertActor, run_episode
from builders.train import collect_demos, collect_on_policy, concat_demos, export_embedded, quantile_stats, train
from builders.workstation import StationConfig, run_expert_episode
from runtime.pi05.model import Pi05
from runtime.observation import Observation
from runtime.policy import EMBEDDED_CAMERAS, Bundle, DensePolicy, PolicyBase, load_bundle
from runtime.preprocess import Normalizer
from runtime.pi05.preprocess import TinyTokenizer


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


class HoldStill(PolicyBase):
    """A policy that commands the pose it sees: the robot never moves unless something else drives it."""

    def __init__(self):
        self.starts, self.calls, self.closed = 0, 0, False

    def infer(self, obs: Observation, episode_start: bool = False) -> dict:
        self.starts += episode_start
        self.calls += 1
        return {"actions": np.tile(obs.state, (10, 1))}

    def close(self) -> None:
        self.closed = True


def test_on_policy_episodes_go_where_the_policy_drives_and_carry_the_experts_labels():
    policy = HoldStill()
    demos = collect_on_policy(lambda task: policy, ["bottle_to_pad"], 2, chunk=10, image_size=16, noise=0.0,
                              expert_share=0.0)
    max_steps = StationConfig(task="bottle_to_pad").max_steps
    assert len(demos.state) == 2 * max_steps  # holding still never succeeds
    assert policy.starts == 2 and policy.calls == 2 * max_steps // 10 and policy.closed
    first = demos.state[:max_steps]
    assert np.allclose(first, first[0], atol=1e-6)  # the robot went where the policy said: nowhere
    # ...and every frame is labelled with how the expert would go on from there
    assert np.abs(demos.actions[:max_steps, -1] - first[:, None]).max() > 0.1


def test_an_expert_share_of_one_is_the_expert_driving_its_own_chunks():
    policy = HoldStill()
    demos = collect_on_policy(lambda task: policy, ["bottle_to_pad"], 1, chunk=10, image_size=16, noise=0.0,
                              expert_share=1.0)
    assert policy.calls == 0
    # its chunks are its own rollouts, so running them open-loop is its closed-loop episode (on-policy seeds
    # are their own: 5,000,000 onwards, away from the demonstrations' and the evaluation's)
    ok, steps = run_expert_episode(StationConfig(task="bottle_to_pad", image_size=16, cameras=EMBEDDED_CAMERAS),
                                   seed=5_000_000, region=0)
    assert ok and len(demos.state) == steps
    assert np.array_equal(demos.actions[:-1, 1:], demos.actions[1:, :-1])
    both = concat_demos(collect_demos(["bottle_to_pad"], 1, chunk=10, image_size=16, noise=0.0), demos)
    assert len(both.state) == len(both.actions) == len(both.task) == len(both.images["cam_wrist"]) > len(demos.state)


def test_worker_processes_collect_the_same_episodes_bit_for_bit(tmp_path):
    from profiling.baselines import PolicyFactory

    tasks = ["bottle_to_pad", "handover"]
    here, there = (collect_demos(tasks, 3, chunk=10, image_size=16, workers=w) for w in (1, 2))
    _assert_same(here, there)
    model, _, stats, _ = _tiny_setup(1)
    stats_t = {k: {s: torch.from_numpy(v) for s, v in d.items()} for k, d in stats.items()}
    ckpt = export_embedded(model, stats_t, tmp_path / "policy", action_dim=14, state_dim=14, meta={})
    factory = PolicyFactory("vanilla", str(ckpt))  # pickles: each worker makes its own policy per family
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # what each worker runs with: the same float sums in both
    try:
        here = collect_on_policy(factory, tasks, 2, chunk=10, image_size=56, expert_share=0.5)
    finally:
        torch.set_num_threads(threads)
    _assert_same(here, collect_on_policy(factory, tasks, 2, chunk=10, image_size=56, expert_share=0.5, workers=2))


def _assert_same(a, b):
    assert a.instructions == b.instructions and a.images.keys() == b.images.keys()
    for x, y in [(a.state, b.state), (a.actions, b.actions), (a.task, b.task)] + [(a.images[c], b.images[c]) for c in a.images]:
        assert x.dtype == y.dtype and np.array_equal(x, y)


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


def test_train_embedded_fine_tunes_a_checkpoint_on_its_own_episodes(tmp_path):
    # The whole script, shrunk: a base run, then two DAgger rounds from it (--init), all exported and loadable.
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "examples" / "train_embedded.py"
    small = ["--episodes", "1", "--batch", "4", "--eval-episodes", "0", "--threads", "1", "--workers", "1"]
    env = {**os.environ, "PYTHONPATH": str(script.parents[1])}
    subprocess.run([sys.executable, str(script), *small, "--steps", "6", "--stop-after", "6", "--dagger-rounds", "0", "--out", str(tmp_path / "base")],
                   check=True, env=env, capture_output=True)
    subprocess.run([sys.executable, str(script), *small, "--init", str(tmp_path / "base"), "--dagger-rounds", "2",
                    "--dagger-episodes", "1", "--dagger-steps", "3", "--dagger-policy", "vanilla,dp_cache", "--out", str(tmp_path / "tuned")],
                   check=True, env=env, capture_output=True)
    card = json.loads((tmp_path / "tuned" / "training.json").read_text())
    assert card["base"]["steps"] == 6 and card["init"] == str(tmp_path / "base") and card["seconds"] > 0
    first, second = card["dagger"]["rounds"]
    assert first["policy"] == "vanilla" and second["policy"] == "dp_cache"  # one driving method per round
    assert first["steps"] == 3 and first["frames"] == card["frames"] + first["new_frames"]
    assert second["frames"] == first["frames"] + second["new_frames"]  # each round trains on all the data so far
    kept = json.loads((tmp_path / "tuned-round1" / "training.json").read_text())
    assert kept["dagger"]["rounds"] == [first]
    base, tuned = load_bundle(tmp_path / "base"), load_bundle(tmp_path / "tuned")
    moved = [not torch.equal(a, b) for a, b in zip(base.model.parameters(), tuned.model.parameters())]
    assert any(moved)
    for key in ("observation.state", "action"):  # fine-tuning keeps the units the weights were trained in
        assert all(np.array_equal(base.normalizer.stats[key][s], tuned.normalizer.stats[key][s]) for s in ("q01", "q99"))
    bad = subprocess.run([sys.executable, str(script), "--init", str(tmp_path / "nowhere")], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "no model.safetensors" in bad.stderr
    # an unknown driving method is refused before any training, not after the base run
    bad = subprocess.run([sys.executable, str(script), "--dagger-policy", "rmuscle_fastest"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "rmuscle_fastest" in bad.stderr
    # a checkpoint trained elsewhere has no training card: it still starts a run (it used to raise)
    (tmp_path / "base" / "training.json").unlink()
    subprocess.run([sys.executable, str(script), *small, "--init", str(tmp_path / "base"), "--dagger-rounds", "0",
                    "--out", str(tmp_path / "bare")], check=True, env=env, capture_output=True)
    assert json.loads((tmp_path / "bare" / "training.json").read_text())["base"] is None


def test_xvla_trains_on_its_own_loss_and_exports_a_checkpoint_that_acts_the_same(tmp_path):
    from runtime.xvla.family import XVLA_TOKENIZER
    from runtime.xvla.model import XVLA
    from runtime.xvla.preprocess import load_bart_tokenizer
    from runtime.xvla.config import xvla_config

    torch.manual_seed(0)
    cfg = xvla_config("xvla_embedded")
    model = XVLA.from_config(cfg, seed=0)
    demos = collect_demos(["bottle_to_pad"], 1, cfg.chunk_size, cfg.image_size)
    stats = {"observation.state": quantile_stats(demos.state), "action": quantile_stats(demos.actions)}
    norm = Normalizer(stats, {"observation.state": "QUANTILES", "action": "QUANTILES"})
    tok = load_bart_tokenizer(XVLA_TOKENIZER)
    result = train(model, demos, norm, tok, steps=40, batch=16, lr=3e-3)
    assert np.mean(result.losses[-5:]) < 0.7 * np.mean(result.losses[:5])
    stats_t = {k: {s: torch.from_numpy(v) for s, v in d.items()} for k, d in stats.items()}
    bundle = load_bundle(export_embedded(model, stats_t, tmp_path / "policy", action_dim=14, state_dim=14, meta={}))
    assert bundle.family == "xvla" and bundle.normalizer.modes["action"] == "QUANTILES"
    i = len(demos.state) // 2
    obs = Observation({c: demos.images[c][i] for c in EMBEDDED_CAMERAS}, demos.state[i], demos.instructions[0])
    actions = DensePolicy(bundle).infer(obs)["actions"]
    in_memory = Bundle(model, tok, norm, bundle.spec, action_dim=14)
    assert actions.shape == (cfg.chunk_size, 14) and np.allclose(DensePolicy(in_memory).infer(obs)["actions"], actions, atol=1e-5)
