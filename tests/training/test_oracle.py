"""The world is solvable: the scripted oracle flies 3D dynamic gates from random starts."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np
import pytest

from onboard.contract import THESIS_SCENARIOS, Scenario
from training.envs import GatesVecEnv
from training.envs.oracle import OracleConfig, aim_points_m, oracle_actions

EPISODES = 1000
RANDOM_EPISODES = 300  # hovering random episodes run to the 1000-step limit: keep the test short


def first_episodes(
    vec: GatesVecEnv, policy: Callable[[GatesVecEnv], np.ndarray]
) -> tuple[np.ndarray, Counter]:
    """Success of each copy's first episode, and how the failures ended."""
    result = np.full(vec.num_envs, -1)
    endings: Counter = Counter()
    vec.reset()
    while np.any(result < 0):
        _, _, done, infos = vec.step(policy(vec))
        for i in np.flatnonzero(done & (result < 0)):
            result[i] = infos[i]["success"]
            endings["truncated" if infos[i]["TimeLimit.truncated"] else infos[i]["collision"]] += 1
    return result.astype(bool), endings


@pytest.mark.slow
def test_oracle_reaches_both_gates_in_99_percent() -> None:
    vec = GatesVecEnv(EPISODES, dims="3d", gates="dynamic", start="random")  # px4, randomised
    vec.seed(2026)
    ok, endings = first_episodes(vec, oracle_actions)
    rate = ok.mean()
    print(f"oracle success {rate:.3f} over {EPISODES} RSP_DG 3D episodes; endings {dict(endings)}")
    assert rate >= 0.99, endings


@pytest.mark.slow
def test_random_policy_success_is_measured() -> None:
    vec = GatesVecEnv(RANDOM_EPISODES, dims="3d", gates="dynamic", start="random")
    vec.seed(7)
    rng = np.random.default_rng(7)
    ok, endings = first_episodes(
        vec, lambda v: rng.uniform(-1, 1, (v.num_envs, 3)).astype(np.float32)
    )
    print(f"random success {ok.mean():.3f} over {RANDOM_EPISODES} episodes; endings {dict(endings)}")
    # Flailing does not fly through two swinging gates: the oracle's rate is not a given.
    assert ok.mean() < 0.05


def test_a_bad_oracle_fails_so_the_bar_means_something() -> None:
    # Aiming where the gate is now (no prediction) at a crawl misses swinging gates often.
    vec = GatesVecEnv(200, dims="3d", gates="dynamic", start="random", omega_rad_s=0.9)
    vec.seed(1)
    naive = OracleConfig(speed_m_s=100.0, lead_s=0.0, iterations=1)
    ok_naive, _ = first_episodes(vec, lambda v: oracle_actions(v.core, naive))
    vec.seed(1)
    ok, _ = first_episodes(vec, oracle_actions)
    assert ok.mean() > ok_naive.mean()


@pytest.mark.parametrize("scenario", THESIS_SCENARIOS, ids=lambda s: s.name)
def test_oracle_solves_every_thesis_scenario(scenario: Scenario) -> None:
    vec = GatesVecEnv(
        200, dims=scenario.dims, gates=scenario.gates, start=scenario.start,
        actions=scenario.actions,
    )
    vec.seed(11)
    ok, endings = first_episodes(vec, oracle_actions)
    assert ok.mean() >= 0.99, endings


@pytest.mark.parametrize("course", ["slalom", "loop", "random"])
def test_oracle_flies_contract_v2_courses(course: str) -> None:
    """On v2 worlds the oracle's action is its direction in the target gate's frame: it flies
    the bundled courses and random ones; the same aim sent as a world direction does not."""
    vec = GatesVecEnv(100, dims="3d", gates="dynamic", start="random", course=course)
    vec.seed(7)
    ok, endings = first_episodes(vec, oracle_actions)
    assert ok.mean() >= 0.97, endings

    def world_frame(v: GatesVecEnv) -> np.ndarray:  # the v1 reading of the same aim
        core = v.core
        d = aim_points_m(core) - core.pos_m
        return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)

    if course != "random":  # random courses may start facing north, where the frames agree
        vec.seed(7)
        wrong, _ = first_episodes(vec, world_frame)
        assert wrong.mean() < 0.5
