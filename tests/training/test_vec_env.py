"""The vector env: exactly N single envs, SB3 auto-reset semantics, and a PPO smoke run."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO

import training.envs  # noqa: F401  (registers the ids)
from onboard.contract import Scenario
from training.envs import GatesVecEnv
from training.envs.oracle import oracle_actions

EPISODE_STEPS = 60  # short, so that truncation and auto-reset happen inside the test


def _actions(vec: GatesVecEnv, rng: np.random.Generator) -> np.ndarray:
    """Oracle actions (episodes that succeed) disturbed by noise (episodes that crash)."""
    a = oracle_actions(vec.core)
    if vec.scenario.actions == "discrete":
        flip = rng.random(vec.num_envs) < 0.3
        return np.where(flip, rng.integers(0, 4, vec.num_envs), a)
    return np.clip(a + rng.normal(0.0, 0.8, a.shape), -1, 1).astype(np.float32)


@pytest.mark.parametrize(
    ("scenario", "observation"),
    [
        (Scenario("3d", "dynamic", "random"), "kf"),
        (Scenario("3d", "static", "fixed"), "raw"),
        (Scenario("2d", "dynamic", "random", "discrete"), "kf"),
        (Scenario("2d", "dynamic", "fixed", "continuous"), "truth"),
    ],
    ids=lambda x: x.name if isinstance(x, Scenario) else x,
)
def test_vec_env_equals_single_envs_exactly(scenario: Scenario, observation: str) -> None:
    n, seed = 6, 100
    kw = dict(dims=scenario.dims, gates=scenario.gates, start=scenario.start,
              actions=scenario.actions, observation=observation)
    vec = GatesVecEnv(n, max_episode_steps=EPISODE_STEPS, **kw)
    vec.seed(seed)
    obs_v = vec.reset()
    env_id = "kfrl/Gates2D-v0" if scenario.dims == "2d" else "kfrl/Gates3D-v0"
    singles = [gym.make(env_id, max_episode_steps=EPISODE_STEPS, **kw) for _ in range(n)]
    obs_s = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(singles)])
    np.testing.assert_array_equal(obs_v, obs_s)

    rng = np.random.default_rng(0)
    dones = 0
    for _ in range(200):
        actions = _actions(vec, rng)
        obs_v, rew_v, done_v, infos_v = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, term, trunc, info = env.step(actions[i])
            assert done_v[i] == (term or trunc)
            assert rew_v[i] == np.float32(r)
            assert infos_v[i]["TimeLimit.truncated"] == (trunc and not term)
            for key in ("success", "gates_passed", "collision", "miss_distance_m"):
                assert infos_v[i][key] == info[key]
            if term or trunc:
                np.testing.assert_array_equal(infos_v[i]["terminal_observation"], o)
                o, _ = env.reset()  # what DummyVecEnv does: continue the env's generator
                dones += 1
            np.testing.assert_array_equal(obs_v[i], o)
    assert dones >= n  # every copy went through at least one auto-reset


def test_time_limit_truncates_inside_the_vec_env() -> None:
    vec = GatesVecEnv(3, gates="static", start="fixed", dynamics="kinematic", max_episode_steps=5)
    vec.seed(0)
    vec.reset()
    hover = np.zeros((3, 3), dtype=np.float32)  # zero action = stop: nothing ever terminates
    for k in range(5):
        _, _, done, infos = vec.step(hover)
        assert done.all() == (k == 4)
    assert all(i["TimeLimit.truncated"] for i in infos)
    assert all("terminal_observation" in i for i in infos)
    assert (vec.core.steps == 0).all()  # already reset for the next episode


def test_seed_none_gives_different_copies() -> None:
    vec = GatesVecEnv(4)
    obs = vec.reset()
    assert len({o.tobytes() for o in obs}) == 4


def test_sb3_ppo_learns_on_the_vec_env() -> None:
    vec = GatesVecEnv(4, gates="dynamic", start="random")
    vec.seed(0)
    model = PPO("MlpPolicy", vec, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256
    action, _ = model.predict(vec.reset(), deterministic=True)
    assert action.shape == (4, 3)
