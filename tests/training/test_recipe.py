"""The from-scratch recipe's SB3 pieces (training/algos/recipe.py): the shaping wrapper keeps the
terminals and the logged scores, the unit-direction actors, and a recipe run that exports with
the parity check passing and the projection inside the exported actor."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC, TD3

from onboard.contract import DT_S, V_MAX_M_S, Scenario
from onboard.policy import OnnxPolicy, manifest_path_for
from training import export
from training.algos.fitting import json_safe
from training.algos.hparams import (
    PROTOCOL_OFF_POLICY,
    PROTOCOL_OFF_POLICY_N_ENVS,
    PROTOCOL_SAC_TARGET_ENTROPY,
    RECIPE_N_STEPS,
    RECIPE_SHAPING_OFF_POLICY,
    protocol_hparams,
    recipe_hparams,
)
from training.algos.recipe import (
    MEAN_RADIUS,
    RAW_REWARD_KEY,
    DirectionFeatures,
    DirectionSACPolicy,
    DirectionTD3Policy,
    ProgressShaping,
    split_shaping,
)
from training.algos.registry import SAC_DEFAULT_STEPS, load_model
from training.cli import train_main
from training.envs import GatesVecEnv
from training.envs.core import COLLISION_REWARD

torch.set_num_threads(1)
RSP_DG = "3d-RSP_DG-continuous"
QUIET = ["--no-progress-bar", "--no-tensorboard"]


def _stepped(venv: ProgressShaping, n_steps: int, seed: int = 0):
    """(raw, shaped, ended, truncated) per step and copy: half the copies fly one fixed
    direction each (they leave the FOV or the world box), half dither (the time limit)."""
    rng = np.random.default_rng(seed)
    venv.reset()
    n = venv.num_envs
    fixed = rng.normal(size=(n, 3))
    rows = []
    for _ in range(n_steps):
        a = np.where(np.arange(n)[:, None] < n // 2, fixed, rng.normal(size=(n, 3)))
        _obs, shaped, dones, infos = venv.step(a)
        raw = np.array([i[RAW_REWARD_KEY] for i in infos])
        trunc = np.array([i.get("TimeLimit.truncated", False) for i in infos])
        rows.append((raw, shaped, dones & ~trunc, dones & trunc))
    return [np.array(col) for col in zip(*rows, strict=True)]


def test_shaping_weights_progress_on_live_steps_and_keeps_the_terminals() -> None:
    base = GatesVecEnv(num_envs=8, dims="3d", gates="dynamic", start="random",
                       max_episode_steps=100)
    base.seed(5)
    raw, shaped, ended, truncated = _stepped(ProgressShaping(base, 0.1, 3.0, 0.5), 400)
    assert ended.any() and truncated.any(), "the run must see both kinds of episode end"
    assert set(np.abs(raw[ended]).round(6)) <= {30.0}  # only the +-30 steps end an episode
    np.testing.assert_allclose(shaped[ended], 0.1 * raw[ended], rtol=1e-6)
    live = ~ended
    np.testing.assert_allclose(shaped[live], 0.1 * (4.0 * raw[live] - 0.5), rtol=1e-5,
                               atol=1e-7)
    np.testing.assert_allclose(shaped[truncated], 0.1 * (4.0 * raw[truncated] - 0.5), rtol=1e-5,
                               atol=1e-7)  # a time limit is not a terminal: shaped as live
    assert np.abs(raw[live]).max() > 1e-3  # progress rewards are not all zero


def test_shaping_refuses_bad_weights_and_split_takes_its_keys() -> None:
    base = GatesVecEnv(num_envs=1, dims="3d")
    for bad in ({"reward_scale": 0.0}, {"progress_weight": -1.0},
                {"reward_scale": float("nan")}, {"step_cost": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            ProgressShaping(base, **bad)
    hp, shaping = split_shaping({"reward_scale": 0.1, "progress_weight": 3, "gamma": 0.99})
    assert hp == {"gamma": 0.99} and shaping == {"reward_scale": 0.1, "progress_weight": 3.0}


def test_episodes_csv_scores_the_envs_own_rewards(tmp_path) -> None:
    """The same first rollout with and without shaping: the logged scores are identical (the
    policy acts the same before its first update; only the learner's rewards differ)."""
    scores = []
    for name, extra in (("shaped", []), ("plain", ["reward_scale=1", "progress_weight=0"])):
        argv = ["--algo", "ppo", "--scenario", RSP_DG, "--steps", "1600", "--n-envs", "4",
                "--out", str(tmp_path), "--run-id", name, *QUIET,
                "--hparam", "n_steps=400", *extra]
        assert train_main(argv) == 0
        with (tmp_path / name / "episodes.csv").open() as f:
            scores.append([(r["score"], r["steps"]) for r in csv.DictReader(f)])
    assert scores[0], "some episode must finish within the first rollout"
    assert scores[0] == scores[1]
    assert any(abs(float(s)) > 25.0 for s, _ in scores[0])  # a +-30 terminal, unscaled


def _obs(n: int, seed: int = 0) -> torch.Tensor:
    return torch.as_tensor(np.random.default_rng(seed).uniform(-1, 1, (n, 5)),
                           dtype=torch.float32)


def test_sac_and_td3_actors_aim_a_unit_direction() -> None:
    env = GatesVecEnv(num_envs=1, dims="3d")
    pk = {"net_arch": [16, 16], "features_extractor_class": DirectionFeatures}
    sac = SAC(DirectionSACPolicy, env, policy_kwargs=dict(pk), device="cpu", seed=0)
    mean, _log_std, _ = sac.actor.get_action_dist_params(_obs(64))
    np.testing.assert_allclose(mean.norm(dim=1).detach().numpy(), MEAN_RADIUS, rtol=1e-4)
    td3 = TD3(DirectionTD3Policy, env, policy_kwargs=dict(pk), device="cpu", seed=0)
    for actor in (td3.actor, td3.actor_target):
        pre_tanh = torch.atanh(actor(_obs(64)))
        np.testing.assert_allclose(pre_tanh.norm(dim=1).detach().numpy(), MEAN_RADIUS,
                                   rtol=1e-4)


@pytest.mark.parametrize("algo", ["sac", "td3", "ppo"])
def test_a_recipe_run_exports_and_passes_the_parity_check(tmp_path, algo) -> None:
    tiny = (["--hparam", "learning_starts=200", "batch_size=32"] if algo != "ppo"
            else ["--hparam", "n_steps=32", "batch_size=64", "n_epochs=2"])
    argv = ["--algo", algo, "--scenario", RSP_DG, "--steps", "600", "--n-envs", "4",
            "--out", str(tmp_path), "--run-id", "run", *QUIET, *tiny]
    assert train_main(argv) == 0
    run_dir = tmp_path / "run"
    conf = json.loads((run_dir / "config.json").read_text())
    # the 3D default: PPO's recipe, SAC's and TD3's protocol set (the recipe over few copies)
    source = "recipe_hparams" if algo == "ppo" else "protocol_hparams"
    assert conf["hparams_source"] == f"training.algos.hparams.{source}"
    out = tmp_path / "policy.onnx"
    assert export.main([str(run_dir), "-o", str(out), "--n-random-obs", "500",
                        "--n-env-obs", "200"]) == 0
    manifest = json.loads(manifest_path_for(out).read_text())
    assert manifest["parity"]["ok"] is True and manifest["parity"]["env"]["ok"] is True
    # The exported actor takes the contract observation and carries the unit projection.
    policy = OnnxPolicy(out, expected_scenario=Scenario.from_name(RSP_DG))
    actions = np.array([policy.act(o) for o in _obs(100, seed=3).numpy()])
    radius = np.linalg.norm(actions if algo == "ppo" else np.arctanh(actions), axis=1)
    np.testing.assert_allclose(radius, 1.0 if algo == "ppo" else MEAN_RADIUS, rtol=1e-4)
    assert np.ptp(actions, axis=0).max() > 1e-2  # not one constant action


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
def test_a_no_flag_off_policy_run_builds_the_protocol_set(tmp_path, algo) -> None:
    """``kfrl-train --algo sac|td3|ddpg --scenario 3d-RSP_DG-continuous`` with no other flags:
    config.json holds the off-policy protocol set (the recipe with few copies, many updates,
    5-step returns; the step cost), with SAC's own 100k-step budget, and the run that trains is
    built from it (the shaping wrapper's weights, SB3's n-step replay buffer)."""
    from stable_baselines3.common.buffers import NStepReplayBuffer

    from training.train import TrainConfig, build_run

    cfg = TrainConfig(algo=algo, scenario=RSP_DG, out=str(tmp_path), tensorboard=False,
                      progress_bar=False)
    run = build_run(cfg, seed=0)
    try:
        conf = json.loads((run.run_dir / "config.json").read_text())
        assert conf["hparams_source"] == "training.algos.hparams.protocol_hparams"
        assert conf["n_envs"] == PROTOCOL_OFF_POLICY_N_ENVS
        assert conf["env_kwargs"]["tracker_kind"] == "pendulum_ekf"
        # SAC's default budget is its own (it drifts down when trained on to 1000 episodes)
        want_budget = {"episodes": 0, "steps": SAC_DEFAULT_STEPS} if algo == "sac" else {
            "episodes": 1000, "steps": 0}
        assert {k: conf["budget"][k] for k in want_budget} == want_budget
        want = protocol_hparams(algo, "3d")
        for key in ("n_steps", "gamma", "batch_size", "gradient_steps", *RECIPE_SHAPING_OFF_POLICY):
            assert conf["hparams"][key] == want[key], key
        assert conf["hparams"]["n_steps"] == PROTOCOL_OFF_POLICY["n_steps"] > RECIPE_N_STEPS
        shaping = run.venv
        assert isinstance(shaping, ProgressShaping)
        assert (shaping.reward_scale, shaping.progress_weight, shaping.step_cost) == (
            RECIPE_SHAPING_OFF_POLICY["reward_scale"],
            RECIPE_SHAPING_OFF_POLICY["progress_weight"], RECIPE_SHAPING_OFF_POLICY["step_cost"])
        assert isinstance(run.model.replay_buffer, NStepReplayBuffer)
        assert run.model.replay_buffer.n_steps == PROTOCOL_OFF_POLICY["n_steps"]
    finally:
        run.venv.close()


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
def test_the_off_policy_step_cost_makes_hovering_worse_than_a_collision(algo) -> None:
    """Hovering in front of a gate until the time limit (no progress, bootstrapped through the
    truncation) must be worth less than the -30 of a failed crossing, or a critic that mostly
    sees failures learns to hover (docs/training.md); flying straight at a gate must still earn
    more than its step cost."""
    hp = recipe_hparams(algo, "3d")
    hover_value = -hp["step_cost"] / (1.0 - hp["gamma"])
    assert hover_value < COLLISION_REWARD
    straight_at_a_gate = (1.0 + hp["progress_weight"]) * V_MAX_M_S * DT_S - hp["step_cost"]
    assert straight_at_a_gate > 0.0


@pytest.mark.parametrize("algo", ["sac", "td3", "ddpg"])
def test_the_off_policy_protocol_set_reaches_config_json_and_the_model(tmp_path, algo) -> None:
    """``kfrl-train --algo sac|td3|ddpg --scenario 3d-RSP_DG-continuous --hparams protocol``: the
    thesis' 1000 episodes over few copies with many updates per env step; config.json holds the
    set and a tiny run trains with it (the model's update ratio, n-step buffer and, for SAC, its
    target entropy are the set's)."""
    from stable_baselines3.common.buffers import NStepReplayBuffer

    from training.train import TrainConfig, build_run

    cfg = TrainConfig(algo=algo, scenario=RSP_DG, hparams="protocol")
    assert (cfg.n_envs, cfg.steps, cfg.episodes_budget()) == (PROTOCOL_OFF_POLICY_N_ENVS, 0,
                                                               1000)
    argv = ["--algo", algo, "--scenario", RSP_DG, "--hparams", "protocol", "--steps", "400",
            "--out", str(tmp_path), "--run-id", "run", *QUIET, "--hparam",
            "learning_starts=100", "batch_size=32"]
    assert train_main(argv) == 0
    conf = json.loads((tmp_path / "run" / "config.json").read_text())
    assert conf["hparams_source"] == "training.algos.hparams.protocol_hparams"
    assert conf["n_envs"] == PROTOCOL_OFF_POLICY_N_ENVS
    assert conf["env_kwargs"]["tracker_kind"] == "pendulum_ekf"
    want, recipe = protocol_hparams(algo, "3d"), recipe_hparams(algo, "3d")
    changed = {k for k in want if k not in recipe or json_safe(want[k]) != json_safe(recipe[k])}
    assert changed == set(PROTOCOL_OFF_POLICY) | ({"target_entropy"} if algo == "sac" else set())
    for key in ("gradient_steps", "n_steps", "learning_rate", "gamma", *RECIPE_SHAPING_OFF_POLICY):
        assert conf["hparams"][key] == json_safe(want[key]), key
    # one update per 2 env steps: 8x the recipe's 1 per 16
    assert want["gradient_steps"] / PROTOCOL_OFF_POLICY_N_ENVS == 0.5
    model = load_model(algo, str(tmp_path / "run" / "model.zip"))
    assert model.gradient_steps == want["gradient_steps"]
    if algo == "sac":
        assert model.target_entropy == PROTOCOL_SAC_TARGET_ENTROPY > -3.0
    # the run that trains is built with the set's n-step buffer (a loaded model has no buffer)
    run = build_run(TrainConfig(algo=algo, scenario=RSP_DG, hparams="protocol",
                                out=str(tmp_path / "built"), tensorboard=False,
                                progress_bar=False), seed=0)
    try:
        assert isinstance(run.model.replay_buffer, NStepReplayBuffer)
        assert run.model.replay_buffer.n_steps == want["n_steps"] > RECIPE_N_STEPS
        assert run.venv.num_envs == PROTOCOL_OFF_POLICY_N_ENVS
    finally:
        run.venv.close()
