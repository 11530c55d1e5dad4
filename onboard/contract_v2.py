"""The contract, version 2: what a policy sees and what its outputs mean on any course (issue 12).

Version 1 (``onboard/contract.py``) is the thesis' world frame: every gate faces north and the
camera looks north. Version 2 expresses everything in the **target gate's frame**, so one policy
flies gates at any heading: a gate passed heading east looks to the policy exactly like one passed
heading north. v1 models keep flying v1-compatible courses; the daemon and the export pick the
version from the model's ``kfrl.contract_version`` metadata and refuse a mismatch.

Frames (``onboard/gateframe.py``): the target gate's frame has x along its normal (the way it is
flown through), y to the flyer's right, z down in its face. Its rotation is
``R = rotation(heading, tilt)``, *without* the swing: the frame is the gate's nominal one, so it
does not turn while the gate swings (the swing shows up as the centre's motion).

Observation (float32, 13 components, each clipped to [-1, 1]), with R the target's rotation:

| index | name       | value                                                                  |
|-------|------------|------------------------------------------------------------------------|
| 0-2   | x, y, z    | R^T (predicted target centre at t + tau - drone position) / POS_SCALE_M |
| 3-5   | vx, vy, vz | R^T (predicted target velocity - drone velocity) / VEL_SCALE_M_S        |
| 6-8   | nx, ny, nz | R^T (next gate's nominal centre - target's nominal centre) / POS_SCALE_M |
| 9-11  | hx, hy, hz | R^T (next gate's unit normal)                                           |
| 12    | last       | 1.0 when the target is the last gate (then 6-11 are 0), else 0.0         |

``tau`` is v1's: distance / v_max. A static gate's predicted velocity is zero. The next gate's
fields use nominal poses only (the course file's, known before the flight), never a detection.

Action: a vector in [-1, 1]^3 **in the target gate's frame** whose direction is the direction of
motion; the NED command is ``v_max * R a / |a|``. Shorter than ``MIN_ACTION_NORM`` means stop.

Yaw is not part of the action; it is a rule (``yaw_setpoint_rad``) applied the same way by the
training environment and the daemon: face the target's predicted centre, turning at most
``YAW_RATE_MAX_RAD_S``. Near the target (horizontally closer than ``YAW_FACE_NEAR_M``) the
bearing to the centre is ill-defined (it flips as the drone crosses the gate), so the rule turns to
the gate's heading instead. The policy therefore never has to learn to keep the gate in view by
turning; the camera follows the target as a gimbal-less racer's pilot would.
"""

from __future__ import annotations

import math

import numpy as np

from onboard.contract import (
    DT_S,
    MIN_ACTION_NORM,
    POS_SCALE_M,
    V_MAX_M_S,
    VEL_SCALE_M_S,
    ContractError,
)
from onboard.gateframe import rotation

CONTRACT_VERSION = "kfrl-contract/2"

OBS_LAYOUT: tuple[str, ...] = ("x", "y", "z", "vx", "vy", "vz", "nx", "ny", "nz",
                               "hx", "hy", "hz", "last")
OBS_DIM = len(OBS_LAYOUT)
ACT_DIM = 3
#: The yaw rule's rate limit. The daemon limits it further to the vehicle's MPC_YAWRAUTO_MAX, and
#: firmware_params sets MPC_YAWRAUTO_MAX to this value, so training and flight turn alike.
YAW_RATE_MAX_DEG_S = 90.0
YAW_RATE_MAX_RAD_S = math.radians(YAW_RATE_MAX_DEG_S)
#: Closer than this (horizontally) to the target's predicted centre, the rule faces the gate's
#: heading rather than the bearing to its centre.
YAW_FACE_NEAR_M = 1.0
YAW_RULE = "face_target"


def gate_rotation(heading_rad: np.ndarray | float, tilt_rad: np.ndarray | float = 0.0) -> np.ndarray:
    """The target frames' rotations ``S + (3, 3)`` (gate-to-world, no swing)."""
    return rotation(heading_rad, tilt_rad)


def _vec(name: str, a: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (n, 3):
        raise ContractError(f"{name}: expected shape ({n}, 3), got {a.shape}")
    return a


def observation_batch(
    R_target: np.ndarray,
    rel_pos_m: np.ndarray,
    rel_vel_m_s: np.ndarray,
    next_offset_m: np.ndarray,
    next_normal: np.ndarray,
    is_last: np.ndarray,
) -> np.ndarray:
    """Observations (N, 13) for N drones. All vectors are NED world vectors (N, 3):
    ``rel_pos_m`` predicted target centre minus drone, ``rel_vel_m_s`` predicted target velocity
    minus drone velocity, ``next_offset_m`` the next gate's nominal centre minus the target's,
    ``next_normal`` the next gate's unit normal; ``R_target`` (N, 3, 3); ``is_last`` (N,) bool:
    where true, the next-gate inputs are ignored. Non-finite inputs (where used) raise."""
    R = np.asarray(R_target, dtype=np.float64)
    n = R.shape[0] if R.ndim == 3 else -1
    if R.shape != (n, 3, 3):
        raise ContractError(f"R_target: expected shape (N, 3, 3), got {R.shape}")
    last = np.asarray(is_last, dtype=bool).reshape(-1)
    if last.shape != (n,):
        raise ContractError(f"is_last: expected shape ({n},), got {last.shape}")
    parts = (
        (_vec("rel_pos_m", rel_pos_m, n), POS_SCALE_M),
        (_vec("rel_vel_m_s", rel_vel_m_s, n), VEL_SCALE_M_S),
        (np.where(last[:, None], 0.0, _vec("next_offset_m", next_offset_m, n)), POS_SCALE_M),
        (np.where(last[:, None], 0.0, _vec("next_normal", next_normal, n)), 1.0),
    )
    obs = np.empty((n, OBS_DIM))
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite input is refused below
        for k, (v, scale) in enumerate(parts):
            obs[:, 3 * k:3 * k + 3] = (R * v[:, :, None]).sum(axis=1) / scale  # R^T v
    obs[:, 12] = last
    if not np.all(np.isfinite(obs)):
        raise ContractError("observation: non-finite input")
    return np.clip(obs, -1.0, 1.0).astype(np.float32)


def action_to_velocity_batch(
    R_target: np.ndarray, actions: np.ndarray, v_max_m_s: float = V_MAX_M_S
) -> np.ndarray:
    """NED velocity commands (N, 3) for N gate-frame actions (N, 3): clipped to [-1, 1],
    normalised, rotated to the world, times ``v_max_m_s``. Non-finite actions give zero (the
    safety layer counts them onboard)."""
    R = np.asarray(R_target, dtype=np.float64)
    a = np.asarray(actions, dtype=np.float64).reshape(-1, ACT_DIM)
    if R.shape != (a.shape[0], 3, 3):
        raise ContractError(f"R_target: expected shape ({a.shape[0]}, 3, 3), got {R.shape}")
    finite = np.all(np.isfinite(a), axis=1)
    a = np.where(finite[:, None], np.clip(a, -1.0, 1.0), 0.0)
    norm = np.linalg.norm(a, axis=1)
    moving = norm >= MIN_ACTION_NORM
    direction = np.zeros_like(a)
    direction[moving] = a[moving] / norm[moving, None]
    return (R * direction[:, None, :]).sum(axis=2) * v_max_m_s


def wrap_rad(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi


def yaw_setpoint_rad(
    yaw_now_rad: np.ndarray | float,
    rel_pos_m: np.ndarray,
    target_heading_rad: np.ndarray | float,
    dt_s: float = DT_S,
    rate_max_rad_s: float = YAW_RATE_MAX_RAD_S,
) -> np.ndarray:
    """The yaw rule, batched: the next yaw setpoint (N,) in [-pi, pi).

    Desired: the bearing of ``rel_pos_m`` (N, 3; predicted target centre minus drone, NED),
    or the target's heading when it is horizontally nearer than ``YAW_FACE_NEAR_M``. The setpoint
    moves from ``yaw_now_rad`` towards it by at most ``rate_max_rad_s * dt_s``, the short way."""
    rel = np.asarray(rel_pos_m, dtype=np.float64).reshape(-1, 3)
    horiz_m = np.hypot(rel[:, 0], rel[:, 1])
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    heading = np.broadcast_to(np.asarray(target_heading_rad, dtype=np.float64), bearing.shape)
    desired = np.where(horiz_m >= YAW_FACE_NEAR_M, bearing, heading)
    now = np.broadcast_to(np.asarray(yaw_now_rad, dtype=np.float64), bearing.shape)
    step = rate_max_rad_s * dt_s
    err = wrap_rad(desired - now)
    return wrap_rad(now + np.clip(err, -step, step))


def metadata(scenario_name: str, course_name: str) -> dict[str, str]:
    """Contract v2 as ONNX metadata: the v1 keys a loader reads, with v2's values, plus the yaw
    rule. ``scenario_name`` says what it was trained on (e.g. ``3d-random_course-continuous``)."""
    return {
        "kfrl.contract_version": CONTRACT_VERSION,
        "kfrl.scenario": scenario_name,
        "kfrl.course": course_name,
        "kfrl.obs_layout": ",".join(OBS_LAYOUT),
        "kfrl.obs_dim": str(OBS_DIM),
        "kfrl.act_dim": str(ACT_DIM),
        "kfrl.actions": "continuous",
        "kfrl.action_frame": "target_gate",
        "kfrl.dt_s": repr(DT_S),
        "kfrl.v_max_m_s": repr(V_MAX_M_S),
        "kfrl.pos_scale_m": repr(POS_SCALE_M),
        "kfrl.vel_scale_m_s": repr(VEL_SCALE_M_S),
        "kfrl.yaw_rule": YAW_RULE,
        "kfrl.yaw_rate_max_deg_s": repr(YAW_RATE_MAX_DEG_S),
        "kfrl.yaw_face_near_m": repr(YAW_FACE_NEAR_M),
    }
