"""kfrl-train: every algorithm trains a few hundred steps and leaves a valid run directory."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from training.cli import build_parser, field_docs, train_main
from training.algos.registry import SAC_DEFAULT_STEPS, algo_class, load_model
from training.episodes import EPISODE_FIELDS
from training.train import TrainConfig, TrainError, train_one

TINY = ["--net-arch", "16", "16", "--no-progress-bar", "--no-tensorboard"]
# Small batches and buffers: the thesis' PER batch of 6000 would dominate a smoke test.
TINY_OFF_POLICY = ["--hparam", "batch_size=32", "learning_starts=50"]

CASES = [
    ("ddpg", "3d-RSP_DG-continuous"),
    ("td3", "3d-FSP_SG-continuous"),
    ("sac", "3d-RSP_DG-continuous"),
    ("ppo", "3d-RSP_DG-continuous"),
    ("ppo", "2d-RSP_DG-discrete"),
    ("dqn", "2d-FSP_SG-discrete"),
    ("d3qn", "2d-RSP_DG-discrete"),
    ("per", "2d-RSP_DG-discrete"),
]


@pytest.mark.parametrize(("algo", "scenario"), CASES)
def test_every_algorithm_writes_a_valid_run_directory(tmp_path, algo, scenario):
    extra = TINY_OFF_POLICY if algo != "ppo" else []
    argv = ["--algo", algo, "--scenario", scenario, "--steps", "240", "--n-envs", "2",
            "--out", str(tmp_path), "--seed", "3", *TINY, *extra]
    assert train_main(argv) == 0
    (run_dir,) = list(tmp_path.iterdir())
    conf = json.loads((run_dir / "config.json").read_text())
    assert conf["algo"] == algo and conf["scenario"] == scenario and conf["seed"] == 3
    assert conf["run_id"] == run_dir.name
    assert conf["result"]["total_timesteps"] >= 240
    assert (run_dir / "done").is_file()
    assert (run_dir / "tb").is_dir() is False  # --no-tensorboard
    model = load_model(algo, str(run_dir / "model.zip"))
    obs = np.zeros((1, model.observation_space.shape[0]), dtype=np.float32)
    action, _ = model.predict(obs, deterministic=True)
    assert model.action_space.contains(np.asarray(action).reshape(model.action_space.shape)
                                       if action.ndim > 1 else int(np.asarray(action)[0]))
    with (run_dir / "episodes.csv").open() as f:
        reader = csv.reader(f)
        assert tuple(next(reader)) == EPISODE_FIELDS
        rows = list(reader)
    # Every finished episode is a row; their steps cannot exceed what was stepped.
    assert sum(int(r[3]) for r in rows) <= conf["result"]["total_timesteps"]
    assert len(rows) == conf["result"]["n_episodes"]


def test_episode_budget_stops_after_exactly_that_many_episodes(tmp_path):
    cfg = TrainConfig(algo="ppo", scenario="3d-RSP_SG-continuous", episodes=5, n_envs=4,
                      dynamics="kinematic", out=str(tmp_path), net_arch=(16, 16),
                      progress_bar=False, tensorboard=False, checkpoint_every=64)
    res = train_one(cfg, seed=1)
    with (res.run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in rows] == [1, 2, 3, 4, 5]
    for r in rows:
        assert float(r["avg_reward_per_step"]) == pytest.approx(
            float(r["score"]) / int(r["steps"]), rel=1e-4, abs=1e-5)
        assert r["seed"] == "1" and r["goal_reached"] in ("0", "1")
        assert float(r["elapsed_s"]) > 0
    assert list((res.run_dir / "checkpoints").glob("model_*.zip"))


def test_dagger_warm_start_imitates_the_oracle(tmp_path):
    """A few thousand steps of DAgger already fly far better than the untrained actor."""
    from training.evaluate import run_episodes, summarise

    cfg = TrainConfig(algo="ppo", scenario="3d-RSP_SG-continuous", steps=64, n_envs=2,
                      out=str(tmp_path), net_arch=(32, 32), progress_bar=False,
                      tensorboard=False, dagger_steps=20_000, dagger_rounds=4,
                      hparams="thesis")  # the warm-start campaign's (MlpPolicy)
    res = train_one(cfg, seed=0)
    assert len(res.config["dagger"]["rounds"]) == 4
    model = algo_class("ppo").load(str(res.run_dir / "model_dagger.zip"), device="cpu")
    untrained = algo_class("ppo").load(str(res.run_dir / "model_dagger.zip"), device="cpu")
    untrained.policy.load_state_dict(
        type(untrained.policy)(untrained.observation_space, untrained.action_space,
                               untrained.lr_schedule, net_arch=[32, 32]).state_dict())

    def actor(m):
        return lambda o: m.predict(o, deterministic=True)[0]

    sc = res.config["scenario"]
    from onboard.contract import Scenario

    kw = res.config["env_kwargs"]
    trained = summarise(run_episodes(actor(model), Scenario.from_name(sc), kw, 40, 1_000_000), 2)
    naive = summarise(run_episodes(actor(untrained), Scenario.from_name(sc), kw, 40, 1_000_000), 2)
    assert trained["success_rate"] > naive["success_rate"] + 0.3


def test_help_documents_every_field():
    docs = field_docs(TrainConfig)
    text = build_parser(TrainConfig, "kfrl-train").format_help()
    for name in ("algo", "n_envs", "observation", "steps", "episodes", "seed"):
        assert docs[name]
        assert docs[name].split()[0] in text
    assert "--n-envs" in text and "--no-randomise" in text and "--seed" in text


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"algo": "dqn", "scenario": "3d-RSP_DG-continuous"}, "algo"),
    ({"algo": "sac", "scenario": "2d-RSP_DG-discrete"}, "algo"),
    ({"algo": "nope"}, "algo"),
    ({"n_envs": -1}, "n_envs"),
    ({"n_envs": 2000}, "n_envs"),
    ({"observation": "pixels"}, "observation"),
    ({"hparam": ("no_equals_sign",)}, "hparam"),
    ({"scenario": "4d-RSP_DG-continuous"}, "scenario"),
])
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(TrainError, match=field):
        TrainConfig(**kwargs)


def test_several_seeds_give_one_run_directory_each():
    cfg = TrainConfig(seed=(0, 1), run_id="x")
    assert [cfg.run_id_for(s) for s in cfg.seed] == ["x_s0", "x_s1"]
    assert TrainConfig(seed=(4,)).run_id_for(4) == "3d-RSP_DG-continuous_sac_kf_s4"


def test_n_envs_defaults_to_the_algorithms_own() -> None:
    """No --n-envs: the hyperparameter set's copies (the 3D default's 8 for SAC, 128 for PPO,
    512 for the fast trainer; one under the thesis' hparams and in 2D); a given one wins."""
    assert TrainConfig(algo="sac").n_envs == 8
    assert TrainConfig(algo="ppo").n_envs == 128
    assert TrainConfig(algo="sac", hparams="thesis").n_envs == 1
    assert TrainConfig(algo="ppo", scenario="2d-RSP_DG-discrete").n_envs == 1
    assert TrainConfig(algo="vecppo").n_envs == 512
    assert TrainConfig(algo="vecppo", n_envs=16).n_envs == 16
    fast = TrainConfig(algo="vecppo", scenario="3d-RSP_DG-continuous")
    assert (fast.steps, fast.tracker_kind) == (3_000_000, "pendulum_ekf")
    with pytest.raises(TrainError, match="vecppo has no thesis hyperparameters"):
        TrainConfig(algo="vecppo", hparams="thesis")
    with pytest.raises(TrainError, match="hparams: must be one of"):
        TrainConfig(algo="sac", hparams="tuned")


@pytest.mark.parametrize(("algo", "policy", "n_envs", "steps", "source"), [
    # SAC's default is its protocol set: 8 copies, its own 100k-step budget
    ("sac", "training.algos.recipe.DirectionSACPolicy", 8, SAC_DEFAULT_STEPS, "protocol_hparams"),
    ("ppo", "training.algos.vecppo.DirectionPolicy", 128, 1_000_000, "recipe_hparams"),
])
def test_kfrl_train_defaults_are_the_from_scratch_recipe(tmp_path, algo, policy, n_envs, steps,
                                                         source):
    """``kfrl-train --algo sac|ppo --scenario 3d-RSP_DG-continuous`` with no other flags trains
    from scratch: the set's kwargs, policy, copies, budget, shaping and tracker (a tiny run's
    config.json; only the budget is cut)."""
    from training.algos import hparams as hp
    from training.algos.fitting import json_safe
    from training.algos.hparams import RECIPE_SHAPING

    recipe_hparams = getattr(hp, source)
    scenario = "3d-RSP_DG-continuous"
    cfg = TrainConfig(algo=algo, scenario=scenario)
    assert (cfg.n_envs, cfg.steps, cfg.tracker_kind) == (n_envs, steps, "pendulum_ekf")
    assert cfg.budget_steps() == (steps or 1000 * 1000)
    tiny = ["--hparam", "learning_starts=100"] if algo == "sac" else []
    assert train_main(["--algo", algo, "--scenario", scenario, "--steps", "300",
                       "--out", str(tmp_path), "--no-progress-bar", *tiny]) == 0
    (run_dir,) = list(tmp_path.iterdir())
    conf = json.loads((run_dir / "config.json").read_text())
    assert conf["hparams_source"] == f"training.algos.hparams.{source}"
    assert conf["policy"] == policy and conf["n_envs"] == n_envs
    assert conf["env_kwargs"]["tracker_kind"] == "pendulum_ekf"
    want = recipe_hparams(algo, "3d")
    for key in ("learning_rate", "gamma", "batch_size", *RECIPE_SHAPING):
        assert conf["hparams"][key] == json_safe(want[key]), key  # a schedule: its repr
    assert conf["hparams"]["policy_kwargs"]["features_extractor_class"] == (
        "training.algos.vecppo.DirectionFeatures")
    assert (run_dir / "tb").is_dir()  # TensorBoard on by default
    thesis = TrainConfig(algo=algo, scenario=scenario, hparams="thesis")
    assert (thesis.n_envs, thesis.steps, thesis.tracker_kind) == (1, 0, "cv")
    assert thesis.budget_steps() == 1000 * 1000  # the thesis' 1000 episodes
