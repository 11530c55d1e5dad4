"""The fast trainer (training/algos/vecppo.py): its GAE, its run directory, and that it learns."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO

from onboard.policy import OnnxPolicy
from training.algos.vecppo import _Buffers
from training.cli import train_main
from training.evaluate import EvalConfig, run_eval
from training.export import main as export_main

TINY = ["--no-progress-bar", "--no-tensorboard"]


def _naive_gae(rewards, values, starts, last_v, last_done, gamma, lam):
    """Textbook GAE, one copy at a time, for comparison."""
    n_steps, n_envs = rewards.shape
    adv = np.zeros_like(rewards)
    for e in range(n_envs):
        gae = 0.0
        for t in reversed(range(n_steps)):
            if t == n_steps - 1:
                nv, live = last_v[e], 1.0 - last_done[e]
            else:
                nv, live = values[t + 1, e], 1.0 - starts[t + 1, e]
            delta = rewards[t, e] + gamma * nv * live - values[t, e]
            gae = delta + gamma * lam * live * gae
            adv[t, e] = gae
    return adv


def test_gae_matches_the_textbook_recursion_across_episode_boundaries():
    rng = np.random.default_rng(0)
    n_steps, n_envs = 7, 5
    buf = _Buffers(n_steps, n_envs, spaces.Box(-1, 1, (3,)), spaces.Box(-1, 1, (3,)))
    rewards = rng.normal(size=(n_steps, n_envs)).astype(np.float32)
    values = rng.normal(size=(n_steps, n_envs)).astype(np.float32)
    starts = (rng.random((n_steps, n_envs)) < 0.3).astype(np.float32)
    last_v = rng.normal(size=n_envs).astype(np.float32)
    last_done = np.array([0, 1, 0, 1, 0], dtype=np.float32)
    buf.rewards, buf.values, buf.starts = (th.as_tensor(x) for x in (rewards, values, starts))
    buf.finish(th.as_tensor(last_v), th.as_tensor(last_done), 0.9, 0.8)
    want = _naive_gae(rewards, values, starts, last_v, last_done, 0.9, 0.8)
    np.testing.assert_allclose(buf.advantages.numpy(), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(buf.returns.numpy(), want + values, rtol=1e-5, atol=1e-5)


def test_lean_log_prob_matches_sb3_evaluate_actions():
    from training.algos.vecppo import DEFAULT_HPARAMS, DirectionPolicy, VecPPO
    from training.envs import GatesVecEnv

    env = GatesVecEnv(num_envs=4, gates="dynamic", start="random")
    hp = {k: v for k, v in DEFAULT_HPARAMS.items() if k != "n_steps"}
    model = VecPPO(DirectionPolicy, env, n_steps=8, seed=0, device="cpu", **hp)
    obs = th.as_tensor(np.random.default_rng(1).uniform(-1, 1, (32, 5)), dtype=th.float32)
    actions = th.as_tensor(np.random.default_rng(2).normal(size=(32, 3)), dtype=th.float32)
    got = model._evaluate(obs, actions)
    want = model.policy.evaluate_actions(obs, actions)
    for g, w in zip(got, want, strict=True):
        th.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


def test_vecppo_run_directory_loads_as_ppo_and_evaluates_and_exports(tmp_path):
    argv = ["--algo", "vecppo", "--scenario", "3d-RSP_DG-continuous", "--steps", "8192",
            "--n-envs", "64", "--out", str(tmp_path), "--seed", "1", "--checkpoint-every",
            "4096", *TINY]
    assert train_main(argv) == 0
    (run_dir,) = list(tmp_path.iterdir())
    conf = json.loads((run_dir / "config.json").read_text())
    assert conf["algo"] == "vecppo" and conf["n_envs"] == 64
    assert conf["result"]["total_timesteps"] >= 8192
    assert (run_dir / "done").is_file() and list((run_dir / "checkpoints").glob("model_*.zip"))
    model = PPO.load(str(run_dir / "model.zip"), device="cpu")  # a plain PPO checkpoint
    obs = np.zeros((4, 5), dtype=np.float32)
    obs[:, 0] = 0.4
    a, _ = model.predict(obs, deterministic=True)
    np.testing.assert_allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-3)  # unit-vector mean
    with (run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows and all(r["seed"] == "1" for r in rows)
    res = run_eval(EvalConfig(source=str(run_dir), episodes=8))
    assert res["metrics"]["episodes"] == 8
    onnx = tmp_path / "policy.onnx"
    assert export_main([str(run_dir), "-o", str(onnx), "--n-random-obs", "200",
                        "--n-env-obs", "50"]) == 0
    policy = OnnxPolicy(onnx)
    np.testing.assert_allclose(policy.act(obs[0]), a[0], atol=1e-4)


@pytest.mark.slow
def test_vecppo_learns_fsp_sg_from_scratch(tmp_path):
    """From scratch (no oracle, no warm start) on 3D FSP_SG with the default PX4-like,
    randomised vehicle: ~0 training success in the first episodes, >= 0.8 on held-out episodes
    after a fixed budget, through model.zip and kfrl-eval."""
    argv = ["--algo", "vecppo", "--scenario", "3d-FSP_SG-continuous", "--steps", "600000",
            "--out", str(tmp_path), "--seed", "0", *TINY]
    assert train_main(argv) == 0
    (run_dir,) = list(tmp_path.iterdir())
    with (run_dir / "episodes.csv").open() as f:
        first = [int(r["goal_reached"]) for r in csv.DictReader(f)][:500]
    assert len(first) == 500 and np.mean(first) <= 0.05
    res = run_eval(EvalConfig(source=str(run_dir), episodes=200))
    assert res["metrics"]["success_rate"] >= 0.8, res["markdown"]


def test_lean_rollout_sample_matches_sb3_distribution():
    """The rollout's lean sampling (vecppo._sample): log-probs and values as SB3's own
    distribution and value head give for the same actions, actions spread by the policy's std
    around its unit-vector mean, and the fused Adam that DirectionPolicy builds."""
    from training.algos.vecppo import DEFAULT_HPARAMS, DirectionPolicy, VecPPO
    from training.envs import GatesVecEnv

    env = GatesVecEnv(num_envs=4, gates="dynamic", start="random")
    hp = {k: v for k, v in DEFAULT_HPARAMS.items() if k not in ("n_steps", "batch_size")}
    model = VecPPO(DirectionPolicy, env, n_steps=8, batch_size=32, seed=0, device="cpu", **hp)
    obs = th.as_tensor(np.random.default_rng(1).uniform(-1, 1, (4000, 5)), dtype=th.float32)
    with th.no_grad():
        actions, values, logp = model._sample(obs)
        dist = model.policy.get_distribution(obs)
        th.testing.assert_close(logp, dist.log_prob(actions), rtol=1e-5, atol=1e-5)
        th.testing.assert_close(values, model.policy.predict_values(obs))
        mean = dist.distribution.mean
    std = float(th.exp(model.policy.log_std).mean())
    z = (actions - mean) / std
    assert abs(float(z.mean())) < 0.05 and abs(float(z.std()) - 1.0) < 0.05
    assert model.policy.optimizer.defaults["fused"] is True


def test_anneal_lr_runs_the_rate_linearly_to_zero_over_the_budget():
    """``anneal_lr`` (a default): the optimiser's rate starts at ``learning_rate`` and falls
    linearly with the budget's progress; without it the rate stays."""
    from training.algos.vecppo import DirectionPolicy, VecPPO
    from training.envs import GatesVecEnv

    env = GatesVecEnv(num_envs=4)
    model = VecPPO(DirectionPolicy, env, n_steps=8, batch_size=32, seed=0, device="cpu",
                   learning_rate=1e-3, anneal_lr=True)
    assert [model.lr_schedule(p) for p in (1.0, 0.5, 0.0)] == pytest.approx([1e-3, 5e-4, 0.0])
    seen, update = [], model._update

    def recording_update(buf):
        stats = update(buf)  # sets the rate for this update first
        seen.append(model.policy.optimizer.param_groups[0]["lr"])
        return stats

    model._update = recording_update
    model.learn(total_timesteps=96)  # three rollouts of 32: progress remaining 2/3, 1/3, 0
    assert seen == pytest.approx([2e-3 / 3, 1e-3 / 3, 0.0])
    plain = VecPPO(DirectionPolicy, env, n_steps=8, batch_size=32, seed=0, device="cpu",
                   learning_rate=1e-3)
    assert plain.lr_schedule(0.0) == pytest.approx(1e-3)
