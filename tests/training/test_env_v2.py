"""The contract-v2 world (training/envs/core_v2.py): gate-frame observations against hand-computed
cases, passes along a tilted normal, off-centre crossings, the yaw rule's state, the camera-frame
FOV, and the v1 worlds left as they were."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import contract_v2
from onboard.course import Box, Camera, Course, Gate, MarkerLayout, Start, load_bundled_course
from training.envs import GatesEnv, GatesVecEnv
from training.envs.core import GatesCore
from training.envs.core_v2 import GatesCoreV2

ZERO = (0.0, 0.0)
CENTRES = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))


def static_gate(k: int, centre: tuple[float, float, float], heading_deg: float,
                tilt_deg: float = 0.0) -> Gate:
    markers = MarkerLayout("DICT_4X4_50", tuple(range(4 * k, 4 * k + 4)), 0.5, CENTRES)
    return Gate(k + 1, 1.5, centre, ZERO, ZERO, ZERO, ZERO, markers, heading_deg=heading_deg,
                tilt_deg=tilt_deg, swinging=False)


def course_of(gates: list[Gate], start_m: tuple[float, float, float]) -> Course:
    world = Box((-10.0, -10.0, -12.0), (30.0, 30.0, 0.0))
    return Course("test-v2", tuple(gates), Camera(), world,
                  Start(start_m, Box(start_m, start_m)), schema=2)


def env_on(course: Course, **kw: object) -> GatesEnv:
    opts = {"gates": "static", "start": "fixed", "observation": "truth", "dynamics": "kinematic",
            "randomise": False, "detection_dropout": 0.0, "detection_noise_m": 0.0,
            "detection_noise_per_m": 0.0}
    opts.update(kw)
    return GatesEnv(course=course, **opts)


def test_gate_frame_observation_matches_hand_computed_case() -> None:
    # Gate 1 at (6, 0, -2.5) facing north-east (45 deg), gate 2 at (10, 4, -2.5) facing 45 deg;
    # the drone at rest at (0, 0, -2.5). In gate 1's frame (x along its normal, y to the right):
    # the target (6, 0, 0) is (6 cos45, -6 sin45, 0); the next gate's offset (4, 4, 0) is
    # (4 sqrt2, 0, 0); its normal is gate 1's, (1, 0, 0).
    c = course_of([static_gate(0, (6.0, 0.0, -2.5), 45.0), static_gate(1, (10.0, 4.0, -2.5), 45.0)],
                  (0.0, 0.0, -2.5))
    env = env_on(c)
    obs, _ = env.reset(seed=0)
    r = math.sqrt(0.5)
    want = np.array([6 * r, -6 * r, 0.0, 0, 0, 0, 4 * math.sqrt(2), 0, 0, 0, 0, 0, 0]) / 20.0
    want[9] = 1.0
    assert obs.shape == (contract_v2.OBS_DIM,)
    np.testing.assert_allclose(obs, want, atol=1e-6)
    assert isinstance(env.core, GatesCoreV2)
    # Start yaw: the bearing to gate 1 (north), then the rule turns at most 90 deg/s.
    assert env.core.yaw_rad[0] == pytest.approx(0.0)
    obs, *_ = env.step(np.array([1.0, 0.0, 0.0], dtype=np.float32))
    # The action is gate 1's normal: the drone moved 0.15 m north-east.
    np.testing.assert_allclose(env.core.pos_m[0], [0.15 * r, 0.15 * r, -2.5], atol=1e-9)
    # Last gate: the next-gate fields are zero and the flag is set.
    env.core.target[0] = 1
    last = env.core.observation()[0]
    assert last[12] == 1.0 and not np.any(last[6:12])


def test_pass_along_a_tilted_normal_is_detected() -> None:
    # A gate tilted 30 deg (flown through climbing), the drone 5 m in front along its normal.
    centre = np.array([8.0, 0.0, -3.5])
    n = np.array([math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))])
    start = tuple(float(v) for v in centre - 5.0 * n)
    env = env_on(course_of([static_gate(0, tuple(centre), 0.0, tilt_deg=30.0)], start))
    env.reset(seed=0)
    for _ in range(60):
        _, reward, terminated, _, info = env.step(np.array([1.0, 0.0, 0.0], np.float32))
        if terminated:
            break
    assert info["success"] and info["gates_passed"] == 1 and info["collision"] is None
    assert reward == 30.0
    assert info["miss_distance_m"][0] < 1e-6
    # It took the climb: the plane was crossed 5 m up the normal, not at x = gate x.
    assert env.core.pos_m[0, 2] < -3.5


@pytest.mark.parametrize("side_m", [0.6, -0.6])
def test_off_centre_crossing_is_a_collision(side_m: float) -> None:
    centre = np.array([8.0, 0.0, -3.5])
    n = np.array([math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))])
    start = tuple(float(v) for v in centre - 5.0 * n + side_m * np.array([0.0, 1.0, 0.0]))
    env = env_on(course_of([static_gate(0, tuple(centre), 0.0, tilt_deg=30.0)], start))
    env.reset(seed=0)
    for _ in range(60):
        _, reward, terminated, _, info = env.step(np.array([1.0, 0.0, 0.0], np.float32))
        if terminated:
            break
    assert info["collision"] == "passed_off_centre" and not info["success"]
    assert reward == -30.0


def test_crossing_the_plane_backwards_is_a_collision() -> None:
    # The drone is put 0.1 m past the plane, 2 m beside the gate (no legal start is past the
    # first gate), and flies back against the normal: a crossing through the back.
    env = env_on(course_of([static_gate(0, (8.0, 0.0, -2.5), 0.0)], (0.0, 0.0, -2.5)),
                 fov_grace_s=5.0)
    env.reset(seed=0)
    env.core.vehicle.pos_m[0] = (8.1, 2.0, -2.5)
    _, reward, terminated, _, info = env.step(np.array([-1.0, 0.0, 0.0], np.float32))
    assert terminated and info["collision"] == "passed_off_centre" and reward == -30.0


def test_camera_frame_fov_follows_the_yaw() -> None:
    env = env_on(course_of([static_gate(0, (8.0, 0.0, -2.5), 0.0)], (0.0, 0.0, -2.5)))
    env.reset(seed=0)
    core = env.core
    rel = np.array([[[0.0, 5.0, 0.0], [5.0, 0.0, 0.0], [5.0, 4.0, 0.0], [5.0, 0.0, 4.0]]])
    dist = np.linalg.norm(rel, axis=2)
    core.yaw_rad[:] = 0.0  # looking north: east is out, north in, 38.7 deg right in, 38.7 deg down in
    assert core.in_camera_view(rel, dist).tolist() == [[False, True, True, False]]
    core.yaw_rad[:] = math.pi / 2  # looking east
    assert core.in_camera_view(rel, dist).tolist() == [[True, False, False, False]]


def test_yaw_turns_at_the_rule_rate() -> None:
    # The start yaw is the bearing to gate 1; turned away by hand, the rule brings it back at
    # 90 deg/s (4.5 deg per 0.05 s step).
    env = env_on(course_of([static_gate(0, (8.0, 0.0, -2.5), 0.0)], (0.0, 0.0, -2.5)),
                 fov_grace_s=5.0)
    env.reset(seed=0)
    env.core.yaw_rad[:] = math.radians(-30.0)
    env.step(np.zeros(3, np.float32))
    assert math.degrees(env.core.yaw_rad[0]) == pytest.approx(-30.0 + 4.5)


def test_fov_grace_bounds_the_time_out_of_view() -> None:
    # Looking 90 deg away from the gate, the rule needs 0.5 s (45 deg to the FOV's edge at
    # 90 deg/s) to bring it back into view: no grace fails at once, a 1 s grace does not.
    def run(grace_s: float) -> str | None:
        env = env_on(course_of([static_gate(0, (8.0, 0.0, -2.5), 0.0)], (0.0, 0.0, -2.5)),
                     fov_grace_s=grace_s)
        env.reset(seed=0)
        env.core.yaw_rad[:] = math.pi / 2
        for _ in range(30):
            _, _, terminated, _, info = env.step(np.zeros(3, np.float32))
            if terminated:
                return info["collision"]
        return None

    assert run(0.0) == "fov"
    assert run(1.0) is None


def test_thesis_course_by_name_is_v2_and_default_stays_v1() -> None:
    v1 = GatesVecEnv(num_envs=2)
    assert type(v1.core) is GatesCore and v1.observation_space.shape == (5,)
    v2 = GatesVecEnv(num_envs=2, course="thesis")
    assert isinstance(v2.core, GatesCoreV2) and v2.observation_space.shape == (13,)
    # The thesis' gates face north: in v2 the gate frame is the world frame.
    np.testing.assert_allclose(v2.core.courses.rotation[0, 0], np.eye(3))


@pytest.mark.parametrize("name", ["slalom", "loop"])
def test_bundled_v2_courses_run_and_the_pursuit_flies_them(name: str) -> None:
    """Flying at the predicted centre (the observation's own direction) passes most gates: the
    world is flyable as built (a sanity bound, not a policy target)."""
    course = load_bundled_course(name, v2_geometry=True)
    venv = GatesVecEnv(num_envs=32, course=name, tracker_kind="pendulum_ekf")
    venv.seed(123)
    obs = venv.reset()
    done_any = np.zeros(32, dtype=bool)
    success = np.zeros(32, dtype=bool)
    for _ in range(1000):
        obs, _, dones, infos = venv.step(obs[:, :3])
        for i in np.flatnonzero(dones & ~done_any):
            success[i] = infos[i]["success"]
        done_any |= dones
        if done_any.all():
            break
    assert done_any.all()
    assert venv.core.n_gates == len(course.gates)
    assert success.mean() >= 0.8


def test_v1_contract_refuses_a_course_that_needs_v2() -> None:
    with pytest.raises(ValueError, match="needs v2 geometry"):
        GatesVecEnv(num_envs=1, course="slalom", contract="v1")
    with pytest.raises(ValueError, match="needs contract v2"):
        GatesVecEnv(num_envs=1, course="random", contract="v1")


def test_yaw_as_action_experiment_turns_by_the_fourth_component() -> None:
    env = env_on(course_of([static_gate(0, (8.0, 0.0, -2.5), 0.0)], (0.0, 0.0, -2.5)),
                 yaw_control="action", fov_grace_s=5.0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (15,) and env.action_space.shape == (4,)
    np.testing.assert_allclose(obs[13:], [0.0, 1.0], atol=1e-7)  # facing the gate's heading
    obs, *_ = env.step(np.array([1.0, 0.0, 0.0, -0.5], np.float32))
    assert math.degrees(env.core.yaw_rad[0]) == pytest.approx(-0.5 * 4.5)
    np.testing.assert_allclose(obs[13:], [math.sin(env.core.yaw_rad[0]),
                                          math.cos(env.core.yaw_rad[0])], atol=1e-6)
