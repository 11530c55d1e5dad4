"""The single Gymnasium env: API conformance, world rules, rewards, infos, seeding, rendering."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import training.envs  # noqa: F401  (registers the ids)
from onboard.contract import DT_S, POS_SCALE_M, THESIS_SCENARIOS, V_MAX_M_S, Scenario
from training.envs import FOV_NEAR_FIELD_M, GatesEnv
from training.envs.core import COLLISION_REWARD, SUCCESS_REWARD
from training.envs.oracle import oracle_action

SCENARIOS = [*THESIS_SCENARIOS, Scenario("2d", "dynamic", "random", "continuous")]
UP, DOWN, RIGHT, LEFT = 0, 1, 2, 3


def make(s: Scenario, **kw: object) -> GatesEnv:
    return GatesEnv(dims=s.dims, gates=s.gates, start=s.start, actions=s.actions, **kw)


def kinematic_2d(**kw: object) -> GatesEnv:
    """Static gates, fixed start, velocity = command: every step moves exactly 0.15 m."""
    return GatesEnv(
        dims="2d", gates="static", start="fixed", actions="discrete", dynamics="kinematic",
        observation="truth", **kw,
    )


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda s: s.name)
def test_env_checkers_pass(scenario: Scenario) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", category=UserWarning)
        gym_check_env(make(scenario), skip_render_check=True)
    sb3_check_env(make(scenario), warn=True)


@pytest.mark.parametrize("scenario", SCENARIOS, ids=lambda s: s.name)
def test_spaces_follow_the_contract(scenario: Scenario) -> None:
    env = make(scenario)
    assert env.observation_space.shape == (scenario.obs_dim,)
    assert env.observation_space.dtype == np.float32
    if scenario.actions == "discrete":
        assert isinstance(env.action_space, gym.spaces.Discrete)
        assert env.action_space.n == 4
    else:
        assert env.action_space.shape == (scenario.n_dims,)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)


def test_registered_ids_have_the_time_limit() -> None:
    for env_id, dims in (("kfrl/Gates2D-v0", "2d"), ("kfrl/Gates3D-v0", "3d")):
        env = gym.make(env_id, gates="static", start="fixed")
        assert env.spec is not None and env.spec.max_episode_steps == 1000
        assert env.unwrapped.scenario.dims == dims
    # A 2D episode that never ends by itself: stepping up and down in place.
    env = gym.make("kfrl/Gates2D-v0", gates="static", start="fixed", dynamics="kinematic")
    env.reset(seed=0)
    for k in range(1000):
        _, _, term, trunc, _ = env.step(UP if k % 2 == 0 else DOWN)
        assert not term
    assert trunc


def test_bad_options_name_the_field() -> None:
    with pytest.raises(ValueError, match="observation"):
        GatesEnv(observation="oracle")
    with pytest.raises(ValueError, match="dynamics"):
        GatesEnv(dynamics="rocket")
    with pytest.raises(ValueError, match="actions"):
        GatesEnv(dims="3d", actions="discrete")
    with pytest.raises(ValueError, match="detection_dropout"):
        GatesEnv(detection_dropout=1.0)


def test_leaving_the_world_box_costs_30_and_terminates() -> None:
    env = kinematic_2d()
    env.reset(seed=0)
    x0 = env.unwrapped.core.pos_m[0, 0]
    world_min_x = env.unwrapped.config.course.world.min_m[0]
    k = 0
    for k in range(200):  # noqa: B007  (k counts the steps taken, used below)
        _, r, term, _, info = env.step(DOWN)  # backwards: the gate stays in view
        if term:
            break
        assert info["collision"] is None
    assert term and r == COLLISION_REWARD and info["collision"] == "world_box"
    assert not info["success"]
    # It ended on the first step beyond the box, not before and not later.
    assert x0 - (k + 1) * V_MAX_M_S * DT_S < world_min_x <= x0 - k * V_MAX_M_S * DT_S + 1e-9


def test_progress_reward_is_the_drop_in_predicted_distance() -> None:
    env = kinematic_2d()
    obs, _ = env.reset(seed=0)
    for action in (UP, UP, RIGHT, DOWN, LEFT, UP):
        new_obs, r, term, _, _ = env.step(action)
        d_prev = np.linalg.norm(obs.astype(np.float64)) * POS_SCALE_M
        d = np.linalg.norm(new_obs.astype(np.float64)) * POS_SCALE_M
        assert r == pytest.approx(d_prev - d, abs=1e-5)
        assert not term
        obs = new_obs
    # Flying straight at a static gate gains exactly one step of distance.
    _, r, _, _, _ = env.step(UP)
    assert r == pytest.approx(V_MAX_M_S * DT_S, abs=1e-5)


def test_oracle_reaches_the_last_gate_for_plus_30() -> None:
    env = GatesEnv(
        dims="3d", gates="static", start="fixed", dynamics="kinematic", observation="truth"
    )
    env.reset(seed=0)
    rewards, infos = [], []
    for _ in range(1000):
        _, r, term, trunc, info = env.step(oracle_action(env))
        rewards.append(r)
        infos.append(info)
        if term or trunc:
            break
    assert term and info["success"] and rewards[-1] == SUCCESS_REWARD
    assert info["gates_passed"] == 2 and info["collision"] is None
    assert len(info["miss_distance_m"]) == 2
    assert all(0.0 <= m <= env.config.course.reach_radius_m for m in info["miss_distance_m"])
    # On the switch step the progress is measured to the gate just reached: one step's worth at
    # most, never the jump to the next gate's distance.
    switch = next(k for k, i in enumerate(infos) if i["gates_passed"] == 1)
    assert infos[switch]["gate_index"] == 1
    assert -0.05 < rewards[switch] <= V_MAX_M_S * DT_S + 1e-6


def test_losing_the_gate_from_view_is_a_fov_collision() -> None:
    env = kinematic_2d()
    env.reset(seed=0)
    for _ in range(40):  # to x = 6 m, 2 m before the first gate
        env.step(UP)
    for _ in range(40):
        _, r, term, _, info = env.step(RIGHT)
        if term:
            break
    assert term and r == COLLISION_REWARD and info["collision"] == "fov"
    rel_y = -env.unwrapped.core.rel_true_m[0, 0, 1]
    assert rel_y > 2.0 - 1e-9  # 45 deg half FOV at 2 m ahead: beyond 2 m to the side


def test_passing_a_gate_off_centre_is_a_collision() -> None:
    env = kinematic_2d()
    env.reset(seed=0)
    for _ in range(4):  # 0.6 m to the side: outside the 0.4 m reach radius
        env.step(RIGHT)
    seen_near = False
    for _ in range(100):
        _, r, term, _, info = env.step(UP)
        seen_near |= info["distance_to_true_centre_m"] < FOV_NEAR_FIELD_M
        if term:
            break
    assert seen_near  # the near field is where the FOV rule is off
    assert term and r == COLLISION_REWARD and info["collision"] == "passed_off_centre"
    assert info["gates_passed"] == 0


def test_info_fields() -> None:
    env = GatesEnv()
    _, info = env.reset(seed=1)
    assert set(info) == {
        "success", "gate_index", "gates_passed", "distance_to_true_centre_m", "collision",
        "miss_distance_m",
    }
    assert info["gate_index"] == 0 and info["gates_passed"] == 0 and info["collision"] is None
    start = env.core.pos_m[0]
    centre = env.core.centres_m[0, 0]
    assert info["distance_to_true_centre_m"] == pytest.approx(np.linalg.norm(centre - start))


@pytest.mark.parametrize("observation", ["kf", "truth", "raw"])
def test_same_seed_same_episode(observation: str) -> None:
    def rollout(seed: int) -> np.ndarray:
        env = GatesEnv(observation=observation)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = [obs]
        for _ in range(50):
            obs, *_ = env.step(rng.uniform(-1, 1, 3).astype(np.float32))
            out.append(obs)
        return np.array(out)

    a, b, c = rollout(5), rollout(5), rollout(6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_2d_keeps_the_drone_altitude() -> None:
    env = GatesEnv(dims="2d", gates="dynamic", start="random", actions="continuous")
    env.reset(seed=3)
    z0 = env.core.pos_m[0, 2]
    rng = np.random.default_rng(0)
    for _ in range(60):
        env.step(rng.uniform(-1, 1, 2).astype(np.float32))
    assert env.core.pos_m[0, 2] == z0


def test_kalman_tracker_is_fed_the_world_frame_detections() -> None:
    env = GatesEnv(gates="static", start="random", dynamics="kinematic")
    env.reset(seed=2)
    errs, pred_errs = [], []
    for _ in range(30):
        _, _, term, _, _ = env.step(oracle_action(env))
        assert not term
        core = env.core
        errs.append(np.linalg.norm(core.tracker.p[0] - core.centres_m[0, 0]))
        pred_errs.append(np.linalg.norm(core.rel_pos_m[0, 0] - core.rel_true_m[0, 0]))
    # The filtered centre converges to the truth (detection sigma is ~0.11 m at 8 m) ...
    assert np.median(errs[10:]) < 0.1
    # ... while the prediction to t + tau (~2.5 s) carries the CV velocity noise times tau.
    assert np.median(pred_errs[10:]) < 1.5


def test_undetected_gate_uses_the_nominal_centre() -> None:
    env = GatesEnv(gates="static", start="fixed", detection_dropout=0.999)
    obs, _ = env.reset(seed=0)
    assert np.all(np.isfinite(obs))
    if not env.core.tracker.initialized[0]:
        nominal = env.core.nominal_m[0] - env.core.pos_m[0]
        np.testing.assert_allclose(obs[:3], nominal / POS_SCALE_M, rtol=1e-6)


def test_rgb_array_render() -> None:
    env = GatesEnv(render_mode="rgb_array")
    env.reset(seed=0)
    first = env.render()
    for _ in range(20):
        env.step(oracle_action(env))
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.shape == first.shape and img.shape[0] > 100 and img.shape[1] > 100
    assert not np.array_equal(img, first)  # the trajectory and the swinging gates moved
    assert GatesEnv().render() is None


def test_demo_saves_the_oracle_trajectory(tmp_path, capsys) -> None:
    import cv2

    from training.envs.demo import main

    out = tmp_path / "demo.png"
    assert main(["--scenario", "3d-RSP_DG-continuous", "--seed", "1", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[2] == 3
    printed = capsys.readouterr().out
    assert "success=True" in printed and "steps=" in printed


def test_tracker_option_is_used_and_checked() -> None:
    from onboard.estimation import TrackerConfig

    slow = TrackerConfig(dims=3, accel_noise_m_s2=0.2)
    env = GatesEnv(tracker=slow)
    assert env.core.tracker.cfg is slow
    default = GatesEnv(detection_noise_m=0.05).core.tracker.cfg
    assert default.meas_noise_m == 0.05 and default.dims == 3
    with pytest.raises(ValueError, match=r"tracker\.dims"):
        GatesEnv(dims="2d", tracker=slow)


def test_gymnasium_render_check_passes() -> None:
    gym_check_env(gym.make("kfrl/Gates3D-v0", render_mode="rgb_array").unwrapped)


def test_tracker_kind_selects_the_pendulum_ekf_only_for_3d_swinging_gates() -> None:
    from onboard.estimation import BatchedPendulumEKF, BatchedTracker

    env = GatesEnv(tracker_kind="pendulum_ekf")
    tracker = env.core.tracker
    assert isinstance(tracker, BatchedPendulumEKF)
    course = env.config.course
    np.testing.assert_array_equal(tracker.pivot_m, [gt.pivot_m for gt in course.gates])
    assert isinstance(GatesEnv().core.tracker, BatchedTracker)  # the default stays CV
    assert isinstance(GatesEnv(gates="static", tracker_kind="pendulum_ekf").core.tracker,
                      BatchedTracker)
    env_2d = GatesEnv(dims="2d", actions="continuous", tracker_kind="pendulum_ekf")
    assert isinstance(env_2d.core.tracker, BatchedTracker)
    with pytest.raises(ValueError, match="tracker_kind"):
        GatesEnv(tracker_kind="particle")


def _fly_at_truth(seed: int, steps: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Actions and observations of the truth env flying at its own observation."""
    env = GatesEnv(observation="truth")
    obs, _ = env.reset(seed=seed)
    actions, observations = [], [obs]
    for _ in range(steps):
        a = obs[:3].copy()
        obs, _, term, _, _ = env.step(a)
        actions.append(a)
        observations.append(obs)
        if term:
            break
    return actions, observations


def test_pendulum_ekf_predicts_the_swinging_gate_better_than_cv() -> None:
    # The same actions give the same trajectory and detections whatever the observation, so the
    # kf observations can be compared with the truth's step by step.
    errors: dict[str, list[float]] = {"cv": [], "pendulum_ekf": []}
    for seed in (1, 2, 3):
        actions, truth = _fly_at_truth(seed, 200)
        for kind, errs in errors.items():
            env = GatesEnv(tracker_kind=kind)
            obs, _ = env.reset(seed=seed)
            for k, a in enumerate(actions):
                obs, _, _, _, _ = env.step(a)
                if k >= 20:  # after the EKF has seen part of a swing
                    errs.append(float(np.linalg.norm(obs[:3] - truth[k + 1][:3]) * POS_SCALE_M))
    med_cv, med_ekf = np.median(errors["cv"]), np.median(errors["pendulum_ekf"])
    # Measured: ~0.04 m vs ~0.28 m.
    assert med_ekf < 0.3 * med_cv
    assert med_ekf < 0.1


def test_vec_env_with_the_pendulum_ekf_matches_the_single_env() -> None:
    from training.envs import GatesVecEnv

    venv = GatesVecEnv(3, tracker_kind="pendulum_ekf")
    venv.seed(10)
    vobs = venv.reset()
    env = GatesEnv(tracker_kind="pendulum_ekf")
    obs, _ = env.reset(seed=11)
    np.testing.assert_array_equal(vobs[1], obs)
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = rng.uniform(-1, 1, (3, 3)).astype(np.float32)
        vobs, _, dones, _ = venv.step(a)
        obs, _, term, _, _ = env.step(a[1])
        if dones[1] or term:
            break
        np.testing.assert_array_equal(vobs[1], obs)
