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


def _per_copy_reset_draws(core, mask: np.ndarray) -> None:
    """The reset's draws one copy at a time, as GatesCore did before the vectorised reset:
    sample_gates, sample_starts and VehicleBatch.reset per copy, from its own generator."""
    from sitl.world import sample_gates, sample_starts

    cfg = core.cfg
    for i in np.flatnonzero(mask):
        rng = core.rngs[i]
        gm = sample_gates(cfg.course, rng, 1, dynamic=core.scenario.gates == "dynamic",
                          omega_rad_s=cfg.omega_rad_s)
        start = sample_starts(cfg.course, rng, 1, random=core.scenario.start == "random")
        one = np.zeros(core.n, dtype=bool)
        one[i] = True
        core.gates.assign(one, gm)
        core.vehicle.reset(one, start, rng if cfg.randomise else None)


@pytest.mark.parametrize(
    "options",
    [
        {"gates": "dynamic", "start": "random", "tracker_kind": "pendulum_ekf"},
        {"gates": "dynamic", "start": "random", "omega_rad_s": 1.8},
        {"gates": "static", "start": "fixed"},
        {"gates": "dynamic", "start": "fixed", "randomise": False},
        {"gates": "static", "start": "random", "dynamics": "kinematic"},
    ],
    ids=lambda o: "-".join(str(v) for v in o.values()),
)
def test_vectorised_reset_equals_the_per_copy_reset_exactly(options) -> None:
    """The batched reset (training/envs/sampling.py) against the per-copy sample_gates /
    sample_starts / VehicleBatch.reset loop it replaced, through many auto-resets: the same
    observations, rewards, dones, gates and vehicle parameters bit for bit."""
    n, steps = 24, 250
    new, old = (GatesVecEnv(n, max_episode_steps=EPISODE_STEPS, **options) for _ in range(2))
    old.core._draw_episodes = lambda mask, rows: _per_copy_reset_draws(old.core, mask)
    for vec in (new, old):
        vec.seed(300)
    np.testing.assert_array_equal(new.reset(), old.reset())
    rng = np.random.default_rng(1)
    dones = 0
    for _ in range(steps):
        actions = _actions(new, rng)
        obs_n, rew_n, done_n, _ = new.step(actions)
        obs_o, rew_o, done_o, _ = old.step(actions)
        np.testing.assert_array_equal(obs_n, obs_o)
        np.testing.assert_array_equal(rew_n, rew_o)
        np.testing.assert_array_equal(done_n, done_o)
        dones += int(done_n.sum())
    for f in ("pivot_m", "rod_length_m", "amplitude_rad", "omega_rad_s", "phase_rad"):
        np.testing.assert_array_equal(getattr(new.core.gates, f), getattr(old.core.gates, f))
    for f in ("pos_m", "vel_m_s", "_wn", "_g_fast", "_g_slow", "_tau", "_delay_steps"):
        np.testing.assert_array_equal(getattr(new.core.vehicle, f), getattr(old.core.vehicle, f))
    assert dones >= 2 * n  # the comparison went through many resets


def test_vectorised_draws_leave_each_generator_where_the_per_copy_draws_do() -> None:
    """Right after the draws (before the reset's first noise block), each copy's generator is
    where the per-copy samplers leave it, and the draws are theirs."""
    from training.envs.sampling import EpisodeSampler

    core = GatesVecEnv(8, gates="dynamic", start="random").core
    sampler = EpisodeSampler(core.cfg.course, core.scenario, None, True)
    a = [np.random.default_rng(7 + i) for i in range(8)]
    core.rngs = [np.random.default_rng(7 + i) for i in range(8)]
    gm, start, vehicle_rng = sampler.draw(a)
    _per_copy_reset_draws(core, np.ones(8, dtype=bool))
    for ra, rb in zip(a, core.rngs, strict=True):
        assert ra.bit_generator.state == rb.bit_generator.state
    for f in ("rod_length_m", "amplitude_rad", "omega_rad_s", "phase_rad"):
        np.testing.assert_array_equal(getattr(gm, f), getattr(core.gates, f))
    np.testing.assert_array_equal(start, core.vehicle.pos_m)
    assert vehicle_rng is not None
