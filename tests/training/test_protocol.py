"""``kfrl-train --hparams protocol``: the from-scratch sets of the thesis protocol (Tables 5.1/5.2
from scratch, scripts/results_tables.sh --from-scratch) reach the run's config.json and model."""

from __future__ import annotations

import json

import pytest

from training.algos.dqn_family import DuelingQNetwork
from training.algos.fitting import json_safe
from training.algos.hparams import (
    PROTOCOL_PPO_LOG_STD_INIT,
    PROTOCOL_PPO_LR,
    RECIPE_SHAPING,
    ExpDecaySchedule,
    protocol_hparams,
    recipe_hparams,
)
from training.algos.per import PrioritizedReplayBuffer
from training.algos.registry import algo_class
from training.cli import train_main
from training.train import TrainConfig, TrainError

PROTOCOL = "training.algos.hparams.protocol_hparams"
RECIPE = "training.algos.hparams.recipe_hparams"


@pytest.mark.parametrize(("algo", "scenario", "policy", "n_envs", "source"), [
    ("ppo", "3d-RSP_DG-continuous", "training.algos.vecppo.DirectionPolicy", 16, PROTOCOL),
    ("ppo", "2d-RSP_DG-discrete", "training.algos.vecppo.DirectionPolicy", 16, PROTOCOL),
    ("d3qn", "2d-FSP_SG-discrete", "MlpPolicy", 4, PROTOCOL),
    ("per", "2d-RSP_DG-discrete", "DuelingMlpPolicy", 4, PROTOCOL),
    ("sac", "3d-RSP_DG-continuous", "training.algos.recipe.DirectionSACPolicy", 8, PROTOCOL),
])
def test_protocol_flag_puts_its_set_in_config_json(tmp_path, algo, scenario, policy, n_envs,
                                                   source):
    cfg = TrainConfig(algo=algo, scenario=scenario, hparams="protocol")
    assert cfg.n_envs == n_envs
    assert (cfg.steps, cfg.episodes_budget()) == (0, 1000)  # the thesis' 1000 episodes
    tiny = [] if algo == "ppo" else ["--hparam", "learning_starts=100"]
    assert train_main(["--algo", algo, "--scenario", scenario, "--hparams", "protocol",
                       "--steps", "400", "--out", str(tmp_path), "--no-progress-bar",
                       "--no-tensorboard", *tiny]) == 0
    (run_dir,) = list(tmp_path.iterdir())
    conf = json.loads((run_dir / "config.json").read_text())
    assert conf["hparams_source"] == source
    assert conf["policy"] == policy and conf["n_envs"] == n_envs
    assert conf["train_args"]["hparams"] == "protocol"
    dims = scenario[:2]
    want = (protocol_hparams(algo, dims, total_timesteps=400) if source == PROTOCOL
            else recipe_hparams(algo, dims))
    for key in ("learning_rate", "gamma", "batch_size", "reward_scale", "progress_weight"):
        assert conf["hparams"][key] == json_safe(want[key]), key
    pk = conf["hparams"]["policy_kwargs"]
    assert pk["features_extractor_class"] == "training.algos.vecppo.DirectionFeatures"
    if dims == "2d":  # (x, y) only: vy is not a position
        assert pk["features_extractor_kwargs"] == {"n_pos": 2}
        assert "tracker_kind" not in conf["env_kwargs"]  # the CV filter in 2D
    else:
        assert conf["env_kwargs"]["tracker_kind"] == "pendulum_ekf"


def test_protocol_ppo_differs_from_the_recipe_where_documented():
    protocol, recipe = protocol_hparams("ppo", "3d"), recipe_hparams("ppo", "3d")
    changed = {k for k in protocol if protocol[k] != recipe[k]}
    assert changed == {"n_steps", "batch_size", "learning_rate", "policy_kwargs"}
    # in the policy, only the initial noise: wider than the recipe's std 1
    pk, recipe_pk = protocol["policy_kwargs"], recipe["policy_kwargs"]
    assert {k for k in pk if pk[k] != recipe_pk.get(k)} == {"log_std_init"}
    assert pk["log_std_init"] == PROTOCOL_PPO_LOG_STD_INIT == 0.75 > recipe_pk["log_std_init"]
    assert (protocol["n_steps"], protocol["batch_size"]) == (32, 128)
    lr = protocol["learning_rate"]
    assert isinstance(lr, ExpDecaySchedule)
    assert (lr.initial, lr.final, lr.decay_steps) == PROTOCOL_PPO_LR == (1e-3, 1e-4, 300_000)
    # SB3 passes progress_remaining = 1 - step / budget: 1e-3 at the start, 1e-4 from 300k on
    assert lr(1.0) == pytest.approx(1e-3) and lr(0.7) == pytest.approx(1e-4)
    assert lr(0.85) == pytest.approx(1e-3 * 0.1 ** 0.5)
    for key, value in RECIPE_SHAPING.items():
        assert protocol_hparams("d3qn", "2d")[key] == value


def test_protocol_per_is_the_dueling_double_dqn_with_prioritized_replay(tmp_path):
    assert train_main(["--algo", "per", "--scenario", "2d-FSP_DG-discrete", "--hparams",
                       "protocol", "--steps", "300", "--out", str(tmp_path),
                       "--no-progress-bar", "--no-tensorboard", "--hparam",
                       "learning_starts=100"]) == 0
    (run_dir,) = list(tmp_path.iterdir())
    model = algo_class("per").load(str(run_dir / "model.zip"), device="cpu")
    assert isinstance(model.q_net, DuelingQNetwork)
    assert model.replay_buffer_class is PrioritizedReplayBuffer


def test_protocol_exploration_decays_over_20k_steps_whatever_the_budget():
    for budget in (100_000, 1_000_000):
        hp = protocol_hparams("d3qn", "2d", total_timesteps=budget)
        assert hp["exploration_fraction"] * budget == pytest.approx(20_000)
    assert protocol_hparams("per", "2d", total_timesteps=10_000)["exploration_fraction"] == 1.0


@pytest.mark.parametrize(("algo", "scenario"), [
    ("vecppo", "3d-RSP_DG-continuous"), ("dqn", "2d-FSP_SG-discrete"),
    ("sac", "3d-FSP_SG-continuous"), ("d3qn", "2d-RSP_SG-discrete"),
])
def test_protocol_where_there_is_no_set(algo, scenario):
    if algo in ("vecppo", "dqn"):
        with pytest.raises(TrainError, match=f"{algo} has no protocol set"):
            TrainConfig(algo=algo, scenario=scenario, hparams="protocol")
    else:  # the others have one in their dims
        assert TrainConfig(algo=algo, scenario=scenario, hparams="protocol").n_envs > 1
    with pytest.raises(ValueError, match="protocol sets cover"):
        protocol_hparams("sac", "2d")
