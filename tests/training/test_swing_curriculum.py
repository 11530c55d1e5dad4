"""The fast-swing training options of vecppo: the ω curriculum (``omega_curriculum``, through
``curriculum.set_omega_high``) and the view shaping (``view_weight``, through
``curriculum.view_ratio``). Both act on the training env only."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from training.algos.vecppo import DEFAULT_HPARAMS, VecPPO
from training.envs import GatesEnv, GatesVecEnv, curriculum
from training.envs.core import FOV_NEAR_FIELD_M


def _env(n: int = 400, **options) -> GatesVecEnv:
    venv = GatesVecEnv(num_envs=n, dims="3d", **options)
    venv.seed(11)
    venv.reset()
    return venv


def _model(env, **hp) -> VecPPO:
    base = {k: v for k, v in DEFAULT_HPARAMS.items() if k != "n_steps"}
    return VecPPO("MlpPolicy", env, n_steps=8, seed=0, device="cpu", **{**base, **hp})


def test_set_omega_high_narrows_new_episodes_with_the_same_random_numbers():
    venv = GatesVecEnv(num_envs=400, dims="3d", omega_range_rad_s=[0.45, 2.2])
    curriculum.set_omega_high(venv.core, 1.2)
    venv.seed(11)
    venv.reset()
    w = venv.core.gates.omega_rad_s
    assert w.min() >= 0.45 and w.max() <= 1.2 and np.ptp(w) > 0.5
    wide = _env(omega_range_rad_s=[0.45, 2.2]).core.gates.omega_rad_s
    assert wide.max() > 1.8
    np.testing.assert_allclose((w - 0.45) / 0.75, (wide - 0.45) / 1.75, atol=1e-12)


def test_set_omega_high_leaves_a_fixed_omega_alone():
    venv = GatesVecEnv(num_envs=20, dims="3d", omega_range_rad_s=[0.45, 2.2], omega_rad_s=2.0)
    curriculum.set_omega_high(venv.core, 0.9)
    venv.seed(3)
    venv.reset()
    assert np.all(venv.core.gates.omega_rad_s == 2.0)


@pytest.mark.parametrize(("progress_done", "want_hi"), [(0.0, 0.9), (0.25, 1.55), (0.5, 2.2),
                                                        (0.9, 2.2)])
def test_omega_curriculum_widens_linearly_to_the_env_range(progress_done, want_hi):
    env = GatesVecEnv(num_envs=8, dims="3d", omega_range_rad_s=[0.45, 2.2])
    model = _model(env, omega_curriculum=[0.9, 0.5])
    model._current_progress_remaining = 1.0 - progress_done
    model._set_omega_high()
    np.testing.assert_allclose(env.core._sampler.swing_hi[2], want_hi)


def test_omega_curriculum_runs_in_learn_and_ends_on_the_full_range():
    env = GatesVecEnv(num_envs=16, dims="3d", omega_range_rad_s=[0.45, 2.2])
    model = _model(env, omega_curriculum=[0.9, 0.5])
    model.learn(16 * 8 * 3)
    np.testing.assert_allclose(env.core._sampler.swing_hi[2], 2.2)


def test_view_ratio_is_one_at_the_fov_edge():
    """Over random flying, ratio <= 1 exactly where the target's true centre is in view (beyond
    the near field and within camera range); 0 inside the near field."""
    venv = _env(n=64)
    core = venv.core
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(40):
        venv.step(rng.normal(size=(64, 3)))
        ratio = curriculum.view_ratio(core)
        idx = np.arange(64)
        dist = core._dist_true_m[idx, core.target]
        in_view = core._in_view[idx, core.target]
        far = (dist > FOV_NEAR_FIELD_M) & (dist <= core._range_m)
        np.testing.assert_array_equal(ratio[far] <= 1.0, in_view[far])
        assert np.all(ratio[dist <= FOV_NEAR_FIELD_M] == 0.0)
        assert np.all((ratio >= 0.0) & (ratio <= 2.0))
        checked += int(far.sum())
    assert checked > 1000


def test_view_bonus_is_potential_based_it_telescopes_over_an_episode():
    """sum_t gamma^t (gamma phi(s_t+1) - phi(s_t)) = -phi(s_0) when the episode ends: the shaping
    cannot change which policy is optimal."""
    env = GatesVecEnv(num_envs=1, dims="3d")
    model = _model(env, view_weight=2.0)
    env.seed(5)
    env.reset()
    model._view_phi = model._view_potential()
    phi0 = float(model._view_phi[0])
    rng = np.random.default_rng(1)
    total, disc = 0.0, 1.0
    for _ in range(1000):
        _, _, dones, _ = env.step(rng.normal(size=(1, 3)) + np.array([[3.0, 0.0, 0.0]]))
        total += disc * float(model._view_bonus(dones)[0])
        disc *= model.gamma
        if dones[0]:
            break
    assert dones[0]
    assert phi0 < 0.0
    assert total == pytest.approx(-phi0 * model.reward_scale, rel=1e-4)


def test_the_options_refuse_bad_values_and_an_env_without_the_core():
    env = GatesVecEnv(num_envs=4, dims="3d")
    for bad in ([0.9], [0.9, 0.0], [-1.0, 0.5], [0.9, 1.5]):
        with pytest.raises((ValueError, TypeError), match=r"omega_curriculum|unpack"):
            _model(env, omega_curriculum=bad)
    with pytest.raises(ValueError, match="view_weight"):
        _model(env, view_weight=-1.0)
    plain = _model(DummyVecEnv([lambda: GatesEnv(dims="3d")]), view_weight=1.0)
    with pytest.raises(ValueError, match="GatesVecEnv"):
        plain.learn(64)


def test_std_anneal_caps_the_std_log_linearly_after_its_start():
    env = GatesVecEnv(num_envs=8, dims="3d")
    model = _model(env, std_anneal=[0.1, 0.5])
    std = model.policy.log_std
    for done, cap in ((0.25, 1.0), (0.75, 0.1 ** 0.5), (1.0, 0.1)):
        with th.no_grad():
            std.fill_(0.0)  # std 1, the default start
        model._current_progress_remaining = 1.0 - done
        model._cap_std()
        np.testing.assert_allclose(std.detach().exp().numpy(), cap, rtol=1e-6)
    with th.no_grad():
        std.fill_(-3.0)  # below the ceiling: left alone
    model._cap_std()
    np.testing.assert_allclose(std.detach().numpy(), -3.0)


def test_std_anneal_ends_learn_at_the_final_std():
    env = GatesVecEnv(num_envs=16, dims="3d")
    model = _model(env, std_anneal=[0.2, 0.0])
    model.learn(16 * 8 * 3)
    assert float(model.policy.log_std.exp().max()) <= 0.2 + 1e-6
    with pytest.raises(ValueError, match="std_anneal"):
        _model(env, std_anneal=[0.0, 0.5])
