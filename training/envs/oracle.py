"""A scripted oracle: fly straight at where the TRUE target centre will be when the drone gets there.

It reads the world's truth (gate swing, vehicle state) from the core, so it is a yardstick that
shows the world is solvable, not a policy to deploy. The aim point is the target centre at
``t + tau`` with ``tau = distance / speed`` solved by fixed-point iteration. Two corrections for
the PX4-like vehicle: its steady-state speed is below the command (PX4's tracking error, total
gain ~0.79), so ``tau`` uses ``speed_m_s``; and it answers a command only after a dead time plus
its lag, so the gate is predicted ``lead_s`` further ahead (the aim's position is still taken from
the drone now: extrapolating the drone too makes it oscillate in front of a static gate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.contract import DISCRETE_MOVES, V_MAX_M_S
from training.envs.core import GatesCore
from training.envs.core_v2 import GatesCoreV2

_MOVE = {name: i for i, (name, _) in enumerate(DISCRETE_MOVES)}


@dataclass(frozen=True)
class OracleConfig:
    speed_m_s: float = 0.8 * V_MAX_M_S  # speed used for tau (what the vehicle really reaches)
    lead_s: float = 0.25  # predict the gate this much later (the vehicle's dead time + lag)
    iterations: int = 3  # fixed-point iterations for tau
    # Discrete (2D): side-step while the lateral error, less what the current sideways velocity
    # will still cover over the lag, exceeds this share of the distance ahead (or the floor).
    # Side-stepping only when |dy| > dx (the plain best-matching move) waits until the gate is at
    # the FOV's 45 deg edge, which is too late for a swinging gate.
    lateral_ratio: float = 0.1
    lateral_floor_m: float = 0.1
    lateral_lag_s: float | None = None  # None: 0.3 s for "px4" dynamics, 0 for "kinematic"

    def __post_init__(self) -> None:
        if not 0.0 < self.speed_m_s <= 100.0:
            raise ValueError(f"speed_m_s: must be in (0, 100], got {self.speed_m_s}")
        if not 0.0 <= self.lead_s <= 2.0:
            raise ValueError(f"lead_s: must be in [0, 2], got {self.lead_s}")
        if not 1 <= self.iterations <= 20:
            raise ValueError(f"iterations: must be in [1, 20], got {self.iterations}")
        if not 0.0 <= self.lateral_ratio <= 10.0:
            raise ValueError(f"lateral_ratio: must be in [0, 10], got {self.lateral_ratio}")
        if not 0.0 <= self.lateral_floor_m <= 10.0:
            raise ValueError(f"lateral_floor_m: must be in [0, 10], got {self.lateral_floor_m}")
        if self.lateral_lag_s is not None and not 0.0 <= self.lateral_lag_s <= 2.0:
            raise ValueError(f"lateral_lag_s: must be None or in [0, 2], got {self.lateral_lag_s}")


def core_of(world: object) -> GatesCore | GatesCoreV2:
    """The core behind a ``GatesCore`` / ``GatesCoreV2``, ``GatesVecEnv`` or (wrapped)
    ``GatesEnv``."""
    if isinstance(world, GatesCore | GatesCoreV2):
        return world
    core = getattr(world, "core", None)
    if core is None:
        core = getattr(getattr(world, "unwrapped", None), "core", None)
    if not isinstance(core, GatesCore | GatesCoreV2):
        raise TypeError(f"world: expected a GatesCore or a KFRL env, got {type(world).__name__}")
    return core


def aim_points_m(world: object, cfg: OracleConfig = OracleConfig()) -> np.ndarray:
    """Where each copy should fly (N, 3): the true target centre at the predicted arrival."""
    core = core_of(world)
    n, g = core.n, core.n_gates
    idx = np.arange(n)
    p = core.pos_m
    t0 = core.t_s + cfg.lead_s
    tau = np.zeros(n)
    aim = core.centres_m[idx, core.target]
    for _ in range(cfg.iterations):
        times = np.broadcast_to((t0 + tau)[:, None], (n, g))
        c, _ = core.true_centres_m(times, with_velocity=False)
        aim = c[idx, core.target]
        tau = np.linalg.norm(aim - p, axis=1) / cfg.speed_m_s
    return aim


def oracle_actions(world: object, cfg: OracleConfig = OracleConfig()) -> np.ndarray:
    """Contract actions (N, dims) continuous or (N,) discrete for all copies of a core or env."""
    core = core_of(world)
    direction = aim_points_m(core, cfg) - core.pos_m
    sc = core.scenario
    d = direction[:, : sc.n_dims]
    if sc.actions == "discrete":
        lag_s = cfg.lateral_lag_s
        if lag_s is None:
            lag_s = 0.0 if core.cfg.dynamics == "kinematic" else 0.3
        dy = d[:, 1] - core.vel_m_s[:, 1] * lag_s
        lateral = np.abs(dy) > np.maximum(cfg.lateral_floor_m, cfg.lateral_ratio * np.abs(d[:, 0]))
        forward = np.where(d[:, 0] >= 0.0, _MOVE["up"], _MOVE["down"])
        side = np.where(dy >= 0.0, _MOVE["right"], _MOVE["left"])
        return np.where(lateral, side, forward).astype(np.int64)
    if isinstance(core, GatesCoreV2):
        # Contract v2: the action is a direction in the target gate's frame, R^T d.
        d = (core.target_rotation * d[:, :, None]).sum(axis=1)
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return (d / np.maximum(norm, 1e-9)).astype(np.float32)


def oracle_action(env: object, cfg: OracleConfig = OracleConfig()) -> np.ndarray | int:
    """The oracle's action for a single ``GatesEnv`` (wrappers allowed)."""
    core = core_of(env)
    a = oracle_actions(core, cfg)
    return int(a[0]) if core.scenario.actions == "discrete" else a[0]
