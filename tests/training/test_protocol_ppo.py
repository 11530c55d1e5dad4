"""``kfrl-train --algo ppo --hparams protocol``: the PPO protocol set (docs/results.md, "How the PPO
protocol set was found") reaches the run's config.json and the trained policy, in 3D only."""

from __future__ import annotations

import json
import math

import pytest

from training.algos.hparams import (
    PROTOCOL_PPO_LOG_STD_INIT,
    PROTOCOL_PPO_LR,
    protocol_hparams,
    recipe_hparams,
)
from training.algos.registry import algo_class
from training.cli import train_main


def _train(tmp_path, scenario: str, *extra: str):
    assert train_main(["--algo", "ppo", "--scenario", scenario, "--hparams", "protocol",
                       "--steps", "600", "--out", str(tmp_path), "--no-progress-bar",
                       "--no-tensorboard", *extra]) == 0
    (run_dir,) = list(tmp_path.iterdir())
    return run_dir, json.loads((run_dir / "config.json").read_text())


def test_protocol_ppo_3d_run_writes_and_trains_with_the_set(tmp_path):
    run_dir, conf = _train(tmp_path, "3d-RSP_DG-continuous")
    hp = conf["hparams"]
    assert (hp["n_steps"], hp["batch_size"], hp["n_epochs"]) == (32, 128, 10)
    assert conf["n_envs"] == 16
    initial, final, decay_steps = PROTOCOL_PPO_LR
    assert hp["learning_rate"].startswith("ExpDecaySchedule(") and f"decay_steps={decay_steps}" \
        in hp["learning_rate"]
    assert f"initial={initial}" in hp["learning_rate"] and f"final={final}" in hp["learning_rate"]
    assert (hp["reward_scale"], hp["progress_weight"]) == (0.1, 3.0)
    assert hp["policy_kwargs"]["log_std_init"] == PROTOCOL_PPO_LOG_STD_INIT
    # the trained policy started from that noise: 600 steps (two updates of 512, 80 Adam steps
    # of <= ~1e-3 each) move its log-std by less than 0.1
    model = algo_class("ppo").load(str(run_dir / "model.zip"), device="cpu")
    log_std = model.policy.log_std.detach().numpy()
    assert log_std.shape == (3,)
    assert log_std == pytest.approx([PROTOCOL_PPO_LOG_STD_INIT] * 3, abs=0.1)
    assert math.exp(log_std.min()) > 1.8  # wider than the recipe's std 1


def test_protocol_ppo_override_still_wins_over_the_set(tmp_path):
    _, conf = _train(tmp_path, "3d-RSP_DG-continuous", "--hparam",
                     'policy_kwargs={"log_std_init": -1.0}')
    pk = conf["hparams"]["policy_kwargs"]
    assert pk["log_std_init"] == -1.0
    assert pk["features_extractor_class"] == "training.algos.vecppo.DirectionFeatures"


def test_protocol_ppo_2d_keeps_its_categorical_set():
    hp = protocol_hparams("ppo", "2d")
    assert "log_std_init" not in hp["policy_kwargs"]  # no Gaussian in 2D
    assert hp["policy_kwargs"]["features_extractor_kwargs"] == {"n_pos": 2}
    assert (hp["n_steps"], hp["batch_size"]) == (32, 128)


def test_protocol_ppo_leaves_the_recipe_alone():
    assert recipe_hparams("ppo", "3d")["policy_kwargs"]["log_std_init"] == 0.0
    first, second = protocol_hparams("ppo", "3d"), protocol_hparams("ppo", "3d")
    first["policy_kwargs"]["log_std_init"] = 9.0  # a fresh dict every call
    assert second["policy_kwargs"]["log_std_init"] == PROTOCOL_PPO_LOG_STD_INIT
