"""Fine-tuning a warm-started off-policy actor: the hold and the behaviour-cloning term."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.pretrain import _actor_parts, regularise_actor
from training.train import TrainConfig, TrainError, algo_class, make_vec_env
from onboard.contract import Scenario


def _sac(seed=0):
    sc = Scenario.from_name("3d-RSP_DG-continuous")
    env = make_vec_env(sc, {"gates": "dynamic", "start": "random", "dynamics": "kinematic"}, 1, seed)
    return algo_class("sac")("MlpPolicy", env, seed=seed, device="cpu", learning_starts=0,
                             batch_size=32, policy_kwargs={"net_arch": [16, 16]})


def _actor_state(model):
    return [p.detach().clone() for p in model.actor.parameters()]


def test_the_actor_is_held_until_the_step_count_then_trains():
    model = _sac()
    before = _actor_state(model)
    data = (np.zeros((10, 5), np.float32), np.zeros((10, 3), np.float32))
    regularise_actor(model, data, bc_weight=0.0, hold_until_steps=200)
    critic_before = [p.detach().clone() for p in model.critic.parameters()]
    model.learn(150)
    assert all(torch.equal(a, b) for a, b in zip(before, _actor_state(model), strict=True))
    assert not all(torch.equal(a, b) for a, b in
                   zip(critic_before, model.critic.parameters(), strict=True))  # critic learnt
    model.learn(100, reset_num_timesteps=False)
    assert not all(torch.equal(a, b) for a, b in zip(before, _actor_state(model), strict=True))


def test_the_bc_term_pulls_the_actor_onto_the_demonstrations():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (512, 5)).astype(np.float32)
    y = np.tile(np.array([[0.6, -0.3, 0.2]], np.float32), (512, 1))  # one constant action

    def error(model):
        _params, forward = _actor_parts(model)
        with torch.no_grad():
            return float(((forward(torch.as_tensor(x)) - torch.as_tensor(y)) ** 2).mean())

    plain, regularised = _sac(), _sac()
    regularise_actor(regularised, (x, y), bc_weight=100.0, hold_until_steps=0)
    start = error(plain)
    plain.learn(300)
    regularised.learn(300)
    assert error(regularised) < 0.2 * start
    assert error(regularised) < 0.5 * error(plain)


def test_fine_tuning_options_need_a_warm_start_and_an_off_policy_actor():
    with pytest.raises(TrainError, match="bc_weight"):
        TrainConfig(algo="sac", bc_weight=10.0)  # no --dagger-steps
    with pytest.raises(TrainError, match="actor_warmup_steps"):
        TrainConfig(algo="ppo", dagger_steps=1000, actor_warmup_steps=100)
    with pytest.raises(TrainError, match="bc_weight"):
        TrainConfig(algo="sac", dagger_steps=1000, bc_weight=float("nan"))
    with pytest.raises(ValueError, match="bc_weight"):
        regularise_actor(_sac(), (np.zeros((1, 5)), np.zeros((1, 3))), -1.0, 0)
