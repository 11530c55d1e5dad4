"""Fine-tuning a warm-started off-policy actor: the hold and the behaviour-cloning term."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from training.pretrain import _actor_parts, regularise_actor
from training.algos.registry import algo_class
from training.train import TrainConfig, TrainError, make_vec_env, train_one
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


def test_margin_loss_matches_hand_computed_values():
    from training.pretrain import _margin_loss

    q = torch.tensor([[1.0, 2.0, 0.5, 0.0], [3.0, 1.0, 2.9, 0.0]])
    labels = torch.tensor([1, 0])
    # row 0: max(1.8, 2.0, 1.3, 0.8) - 2.0 = 0; row 1: max(3.0, 1.8, 3.7, 0.8) - 3.0 = 0.7
    assert float(_margin_loss(q, labels, 0.8)) == pytest.approx(0.35)


def test_dagger_on_a_q_network_makes_the_oracle_move_greedy(tmp_path):
    """D3QN warm start: the margin loss (not a cross-entropy on Q-values) on DAgger data."""
    cfg = TrainConfig(algo="d3qn", scenario="2d-RSP_SG-discrete", steps=64, n_envs=2,
                      dynamics="kinematic", out=str(tmp_path), net_arch=(32, 32),
                      progress_bar=False, tensorboard=False, dagger_steps=8_192, dagger_rounds=4,
                      hparam=("learning_starts=0", "batch_size=32"))
    res = train_one(cfg, seed=0)
    rounds = res.config["dagger"]["rounds"]
    assert rounds[-1]["loss"] < 0.5 * rounds[0]["loss"]
    model = algo_class("d3qn").load(str(res.run_dir / "model_dagger.zip"), device="cpu")
    for p, pt in zip(model.q_net.parameters(), model.q_net_target.parameters(), strict=True):
        assert torch.equal(p, pt)  # the target network starts from the warm start


def test_margin_weight_must_be_a_number():
    with pytest.raises(TrainError, match="margin_weight"):
        TrainConfig(algo="per", scenario="2d-RSP_DG-discrete", margin_weight=-1.0)
