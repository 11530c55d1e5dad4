"""The algorithm registry and the env options: each is spelled once, and everything that names
an algorithm or an env option reads it from there."""

from __future__ import annotations

import dataclasses

import pytest

from onboard.contract import Scenario
from training import envs, export, sweep
from training.algos import registry
from training.envs.core import EnvConfig
from training.train import TrainConfig, TrainError, env_kwargs_for


def test_the_algorithm_lists_derive_from_the_specs() -> None:
    specs = registry.ALGO_SPECS
    assert {"ddpg", "td3", "sac", "ppo", "dqn", "d3qn", "per"} <= set(registry.ALGOS)
    assert len(set(registry.ALGOS)) == len(registry.ALGOS)
    assert set(registry.CONTINUOUS_ALGOS) == {n for n, s in specs.items()
                                             if s.actions == ("continuous",)}
    assert set(registry.DISCRETE_ALGOS) == {n for n, s in specs.items()
                                           if s.actions == ("discrete",)}
    assert specs["ppo"].trains_on("continuous") and specs["ppo"].trains_on("discrete")
    assert registry.spec("PERDQN") is registry.spec("per") is specs["per"]
    with pytest.raises(ValueError, match="algo: must be one of"):
        registry.spec("a2c")


def test_a_tiny_budget_shrinks_what_the_spec_says_it_fills() -> None:
    from training.train import fit_to_budget

    rollout = fit_to_budget("ppo", {"n_steps": 2048, "batch_size": 64}, 4, 400)
    assert rollout["n_steps"] == 100 and "buffer_size" not in rollout
    replay = fit_to_budget("sac", {"buffer_size": 1_000_000}, 4, 400)
    assert replay["buffer_size"] == 1000 and "n_steps" not in replay


def test_every_user_reads_the_registry() -> None:
    sc_2d = Scenario("2d", "static", "fixed", "discrete")
    sc_3d = Scenario("3d", "dynamic", "random", "continuous")
    for name, s in registry.ALGO_SPECS.items():
        for sc in (sc_2d, sc_3d):
            assert sweep.compatible(name, sc) == s.trains_on(sc.actions)
    with pytest.raises(TrainError, match="sac needs continuous actions"):
        TrainConfig(algo="sac", scenario=sc_2d.name)
    with pytest.raises(TrainError, match=r"dqn needs discrete actions \(2D\)"):
        TrainConfig(algo="dqn", scenario=sc_3d.name)
    with pytest.raises(export.ExportError, match="algo: must be one of"):
        export.load_model(__file__, "a2c")  # type: ignore[arg-type]


def test_a_spec_refuses_an_unknown_action_kind_or_head() -> None:
    base = registry.ALGO_SPECS["sac"]
    with pytest.raises(ValueError, match="actions"):
        dataclasses.replace(base, actions=("hybrid",))
    with pytest.raises(ValueError, match="head"):
        dataclasses.replace(base, head="value")


def test_env_options_are_the_scenario_and_the_env_config_fields() -> None:
    fields = [f.name for f in dataclasses.fields(EnvConfig) if f.name != "scenario"]
    assert envs.ENV_OPTIONS == ("dims", "gates", "start", "actions", *fields)
    cfg = envs.make_config(dims="2d", detection_dropout=0.2, tracker_kind="pendulum_ekf")
    assert cfg.scenario.actions == "discrete" and cfg.detection_dropout == 0.2
    assert cfg.detection_noise_m == cfg.course.detection_noise_m  # None: the course's
    for build in (envs.make_config, envs.GatesEnv, lambda **kw: envs.GatesVecEnv(2, **kw)):
        with pytest.raises(TypeError, match="unknown env option"):
            build(no_such_option=1)
    with pytest.raises(TypeError, match="max_episode_steps"):
        envs.GatesEnv(max_episode_steps=5)  # gym.make's TimeLimit, not an env option


def test_a_runs_env_kwargs_are_what_config_json_has_always_held() -> None:
    sc_3d = Scenario("3d", "dynamic", "random", "continuous")
    assert env_kwargs_for(sc_3d, "kf", "px4", True) == {
        "gates": "dynamic", "start": "random", "observation": "kf", "dynamics": "px4",
        "randomise": True}
    sc_2d = Scenario("2d", "static", "fixed", "discrete")
    kw = env_kwargs_for(sc_2d, "truth", "kinematic", False, "pendulum_ekf")
    assert list(kw) == ["gates", "start", "observation", "dynamics", "randomise",
                        "tracker_kind", "actions"]
    env = envs.GatesVecEnv(1, dims="2d", **kw)
    assert env.config.scenario == sc_2d
    with pytest.raises(TypeError, match="unknown env option"):
        envs.env_kwargs(sc_2d, observaton="kf")
