"""Random courses (training/envs/random_course.py): valid v2 courses from the documented
distribution, reproducible from their seed, and held-out seeds that training never draws."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from onboard.course import parse_course
from onboard.course_toml import dump_course
from training.envs import GatesVecEnv
from training.envs import random_course as rc

SEEDS = [*range(0, 150), *range(rc.HELDOUT_SEED_MIN, rc.HELDOUT_SEED_MIN + 50), 999_999]


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize("seed", SEEDS[::10])
def test_random_course_round_trips_through_the_v2_schema(seed: int) -> None:
    c = rc.random_course(seed)
    text = dump_course(c)
    assert parse_course(tomllib.loads(text)) == c  # parse_course runs every v2 check


def test_random_courses_follow_the_distribution() -> None:
    counts, swinging, total = set(), 0, 0
    for seed in SEEDS:
        c = rc.random_course(seed)
        g = len(c.gates)
        counts.add(g)
        assert rc.MIN_GATES <= g <= rc.MAX_GATES
        centres = np.array([c.nominal_centre_m(k) for k in range(g)])
        start = np.array(c.start.fixed_m)
        assert abs(c.gates[0].heading_deg) <= rc.FIRST_HEADING_DEG + 1e-9
        for k in range(g):
            prev = centres[k - 1] if k else start
            spacing = float(np.hypot(*(centres[k] - prev)[:2]))
            assert rc.SPACING_M[0] - 1e-9 <= spacing <= rc.SPACING_M[1] + 1e-9
            if k:
                turn = _wrap_deg(c.gates[k].heading_deg - c.gates[k - 1].heading_deg)
                assert abs(turn) <= rc.TURN_DEG + 1e-9
            gate = c.gates[k]
            swinging += gate.swinging
            total += 1
            if gate.swinging:
                assert gate.omega_rad_s == rc.OMEGA_RAD_S and gate.tilt_deg == 0.0
            assert abs(gate.tilt_deg) <= rc.TILT_DEG
        assert c.world.contains(c.start.random.min_m) and c.world.contains(c.start.random.max_m)
    assert counts == set(range(rc.MIN_GATES, rc.MAX_GATES + 1))
    assert 0.25 < swinging / total < 0.55  # static and swinging mixed (p = 0.4)


def test_random_course_is_a_function_of_its_seed() -> None:
    a = [dump_course(rc.random_course(s)) for s in (3, 1_000_003)]
    rc.random_course.cache_clear()
    b = [dump_course(rc.random_course(s)) for s in (3, 1_000_003)]
    assert a == b
    assert dump_course(rc.random_course(4)) != a[0]
    with pytest.raises(ValueError, match="seed"):
        rc.random_course(rc.HELDOUT_SEED_MAX)


def _course_seeds(venv: GatesVecEnv) -> list[int]:
    return [int(c.name.rsplit("-", 1)[1]) for c in venv.core.courses.course]


def test_training_and_held_out_course_seeds_are_disjoint() -> None:
    assert rc.seed_range(False)[1] <= rc.seed_range(True)[0]
    train = GatesVecEnv(num_envs=64, course="random")
    train.seed(0)
    train.reset()
    held = GatesVecEnv(num_envs=64, course="random", course_seeds="heldout")
    held.seed(0)  # the same episode seeds: only the course seed set differs
    held.reset()
    s_train, s_held = _course_seeds(train), _course_seeds(held)
    assert max(s_train) < rc.HELDOUT_SEED_MIN <= min(s_held)
    assert len(set(s_train)) == 64  # per copy a different course
    # Padded to six slots, each copy stops at its own last gate.
    assert train.core.n_gates == rc.MAX_GATES
    np.testing.assert_array_equal(train.core.courses.n_gates,
                                  [len(rc.random_course(s).gates) for s in s_train])


def test_random_course_env_is_reproducible_from_its_seed() -> None:
    def trajectory() -> np.ndarray:
        venv = GatesVecEnv(num_envs=4, course="random")
        venv.seed(7)
        obs = [venv.reset()]
        for _ in range(40):
            o, *_ = venv.step(obs[-1][:, :3])
            obs.append(o)
        return np.stack(obs)

    np.testing.assert_array_equal(trajectory(), trajectory())


def test_first_gate_is_flown_away_from_the_start() -> None:
    for seed in SEEDS[:40]:
        c = rc.random_course(seed)
        d = np.array(c.nominal_centre_m(0)) - np.array(c.start.fixed_m)
        h = c.gates[0].heading_rad
        cos = (d[0] * math.cos(h) + d[1] * math.sin(h)) / np.hypot(d[0], d[1])
        assert cos >= math.cos(math.radians(45.0)) - 1e-9
