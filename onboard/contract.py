"""The contract: the one definition of what a policy sees and what its outputs mean.

Training builds observations with these functions, the export CLI writes ``CONTRACT_VERSION`` and
the constants into the ONNX metadata, and the daemon refuses a model whose contract differs from
its own. Nothing else may compute an observation or interpret an action.

Frames: NED course frame (x north along the course, y east, z down). The camera looks along +x.

Observation (float32, every component clipped to [-1, 1]):

| scenario              | layout                                   |
|-----------------------|------------------------------------------|
| 2D, static gates      | (x, y) / POS_SCALE_M                     |
| 2D, dynamic gates     | (x, y) / POS_SCALE_M, ẏ / VEL_SCALE_M_S   |
| 3D, static gates      | (x, y, z) / POS_SCALE_M                  |
| 3D, dynamic gates     | (x, y, z) / POS_SCALE_M, (ẏ, ż) / VEL_SCALE_M_S |

where (x, y, z) is the target gate centre predicted at ``t + tau`` minus the drone position now,
(ẏ, ż) the predicted gate velocity minus the drone velocity, and ``tau = distance / v_max`` (the
thesis' time to reach the gate).

Action: continuous, a vector in [-1, 1]^dims whose *direction* is the direction of motion; the
command is ``v_max * a / |a|`` (the thesis moves one unit per step; here one step is ``dt`` seconds
at ``v_max``). A vector shorter than ``MIN_ACTION_NORM`` means "stop". Discrete (2D): the four moves
Up (+x), Down (-x), Right (+y), Left (-y).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np

CONTRACT_VERSION = "kfrl-contract/1"

DT_S = 0.05  # control period: 20 Hz, the rate the daemon flies at
V_MAX_M_S = 3.0  # commanded speed; firmware_params' MPC_XY_VEL_MAX must allow it
POS_SCALE_M = 20.0  # relative positions are divided by this, then clipped to [-1, 1]
VEL_SCALE_M_S = 5.0  # relative velocities likewise
MIN_ACTION_NORM = 1e-6
MAX_EPISODE_STEPS = 1000  # the thesis' max_buffer_episode_steps

Dims = Literal["2d", "3d"]
GatesKind = Literal["static", "dynamic"]
StartKind = Literal["fixed", "random"]
ActionsKind = Literal["discrete", "continuous"]

#: Discrete moves (2D): index -> unit direction in the x-y plane.
DISCRETE_MOVES: tuple[tuple[str, tuple[float, float]], ...] = (
    ("up", (1.0, 0.0)),
    ("down", (-1.0, 0.0)),
    ("right", (0.0, 1.0)),
    ("left", (0.0, -1.0)),
)
_DISCRETE_DIRS = np.array([d for _, d in DISCRETE_MOVES], dtype=np.float64)


class ContractError(ValueError):
    """A scenario or an input does not fit the contract."""


@dataclass(frozen=True)
class Scenario:
    """One of the thesis' scenarios: e.g. ``Scenario("3d", "dynamic", "random")`` is RSP_DG 3D."""

    dims: Dims = "3d"
    gates: GatesKind = "dynamic"
    start: StartKind = "random"
    actions: ActionsKind = "continuous"

    def __post_init__(self) -> None:
        if self.dims not in ("2d", "3d"):
            raise ContractError(f"dims: must be '2d' or '3d', got {self.dims!r}")
        if self.gates not in ("static", "dynamic"):
            raise ContractError(f"gates: must be 'static' or 'dynamic', got {self.gates!r}")
        if self.start not in ("fixed", "random"):
            raise ContractError(f"start: must be 'fixed' or 'random', got {self.start!r}")
        if self.actions not in ("discrete", "continuous"):
            raise ContractError(f"actions: must be 'discrete' or 'continuous', got {self.actions!r}")
        if self.dims == "3d" and self.actions == "discrete":
            raise ContractError("actions: 3D scenarios are continuous only (the thesis' ch. 3.3)")

    @property
    def n_dims(self) -> int:
        return 2 if self.dims == "2d" else 3

    @property
    def obs_layout(self) -> tuple[str, ...]:
        pos = ("x", "y") if self.dims == "2d" else ("x", "y", "z")
        if self.gates == "static":
            return pos
        return (*pos, "vy") if self.dims == "2d" else (*pos, "vy", "vz")

    @property
    def obs_dim(self) -> int:
        return len(self.obs_layout)

    @property
    def act_dim(self) -> int:
        """Continuous: vector length; discrete: number of moves."""
        return len(DISCRETE_MOVES) if self.actions == "discrete" else self.n_dims

    @property
    def thesis_name(self) -> str:
        """The thesis' run prefix, e.g. ``RSP_DG`` (the dims are implied by the algorithm there)."""
        return f"{'FSP' if self.start == 'fixed' else 'RSP'}_{'SG' if self.gates == 'static' else 'DG'}"

    @property
    def name(self) -> str:
        """A unique id: ``3d-RSP_DG-continuous``."""
        return f"{self.dims}-{self.thesis_name}-{self.actions}"

    @classmethod
    def from_name(cls, name: str) -> Scenario:
        try:
            dims, prefix, actions = name.split("-")
            start, gates = prefix.split("_")
            return cls(
                dims=dims,  # type: ignore[arg-type]
                gates={"SG": "static", "DG": "dynamic"}[gates],  # type: ignore[arg-type]
                start={"FSP": "fixed", "RSP": "random"}[start],  # type: ignore[arg-type]
                actions=actions,  # type: ignore[arg-type]
            )
        except (ValueError, KeyError):
            raise ContractError(
                f"scenario name {name!r}: expected e.g. '3d-RSP_DG-continuous'"
            ) from None


#: The thesis' eight scenarios: 2D discrete and 3D continuous, x FSP/RSP x SG/DG.
THESIS_SCENARIOS: tuple[Scenario, ...] = tuple(
    Scenario(dims=d, gates=g, start=s, actions="discrete" if d == "2d" else "continuous")  # type: ignore[arg-type]
    for d in ("2d", "3d")
    for s in ("fixed", "random")
    for g in ("static", "dynamic")
)


@dataclass(frozen=True)
class ContractConstants:
    """What a model was trained against; exported into ONNX metadata and checked at load."""

    version: str = CONTRACT_VERSION
    dt_s: float = DT_S
    v_max_m_s: float = V_MAX_M_S
    pos_scale_m: float = POS_SCALE_M
    vel_scale_m_s: float = VEL_SCALE_M_S

    def as_dict(self) -> dict[str, str | float]:
        return asdict(self)


CONSTANTS = ContractConstants()


def time_to_reach_s(distance_m: np.ndarray | float, v_max_m_s: float = V_MAX_M_S) -> np.ndarray:
    """The thesis' prediction horizon: tau = distance / speed."""
    return np.asarray(distance_m, dtype=np.float64) / v_max_m_s


def observation_batch(
    scenario: Scenario, rel_pos_m: np.ndarray, rel_vel_m_s: np.ndarray | None = None
) -> np.ndarray:
    """Observations for N drones: ``rel_pos_m`` (N, 3) predicted gate minus drone; ``rel_vel_m_s``
    (N, 3) predicted gate velocity minus drone velocity (needed for dynamic gates). Non-finite
    inputs raise: an observation built from NaN must never reach a policy."""
    rel_pos = np.asarray(rel_pos_m, dtype=np.float64)
    if rel_pos.ndim != 2 or rel_pos.shape[1] != 3:
        raise ContractError(f"rel_pos_m: expected shape (N, 3), got {rel_pos.shape}")
    n = scenario.n_dims
    parts = [rel_pos[:, :n] / POS_SCALE_M]
    if scenario.gates == "dynamic":
        if rel_vel_m_s is None:
            raise ContractError("rel_vel_m_s: dynamic-gate scenarios need the relative velocity")
        rel_vel = np.asarray(rel_vel_m_s, dtype=np.float64)
        if rel_vel.shape != rel_pos.shape:
            raise ContractError(f"rel_vel_m_s: expected shape {rel_pos.shape}, got {rel_vel.shape}")
        parts.append(rel_vel[:, 1:n] / VEL_SCALE_M_S)
    obs = np.concatenate(parts, axis=1)
    if not np.all(np.isfinite(obs)):
        raise ContractError("observation: non-finite input")
    return np.clip(obs, -1.0, 1.0).astype(np.float32)


def observation(
    scenario: Scenario, rel_pos_m: np.ndarray, rel_vel_m_s: np.ndarray | None = None
) -> np.ndarray:
    """One observation, shape (obs_dim,): see :func:`observation_batch`."""
    rv = None if rel_vel_m_s is None else np.asarray(rel_vel_m_s, dtype=np.float64).reshape(1, 3)
    return observation_batch(
        scenario, np.asarray(rel_pos_m, dtype=np.float64).reshape(1, 3), rv
    )[0]


def action_to_velocity_batch(
    scenario: Scenario, actions: np.ndarray, v_max_m_s: float = V_MAX_M_S
) -> np.ndarray:
    """Velocity commands (N, 3) NED in m/s for N actions. Continuous actions are clipped to
    [-1, 1] first (what a squashed actor would emit); non-finite actions give zero velocity and
    the caller counts them (the safety layer does that onboard)."""
    if scenario.actions == "discrete":
        idx = np.asarray(actions).reshape(-1)
        if idx.dtype.kind not in "iu":
            if not np.all(np.isfinite(idx)):
                raise ContractError("discrete action: not finite")
            idx = idx.astype(np.int64)
        if np.any((idx < 0) | (idx >= len(DISCRETE_MOVES))):
            raise ContractError(f"discrete action: must be in [0, {len(DISCRETE_MOVES) - 1}]")
        out = np.zeros((idx.shape[0], 3))
        out[:, :2] = _DISCRETE_DIRS[idx] * v_max_m_s
        return out
    a = np.asarray(actions, dtype=np.float64).reshape(-1, scenario.n_dims)
    finite = np.all(np.isfinite(a), axis=1)
    a = np.where(finite[:, None], np.clip(a, -1.0, 1.0), 0.0)
    norm = np.linalg.norm(a, axis=1)
    moving = norm >= MIN_ACTION_NORM
    direction = np.zeros_like(a)
    direction[moving] = a[moving] / norm[moving, None]
    out = np.zeros((a.shape[0], 3))
    out[:, : scenario.n_dims] = direction * v_max_m_s
    return out


def action_to_velocity(
    scenario: Scenario, action: np.ndarray | int, v_max_m_s: float = V_MAX_M_S
) -> np.ndarray:
    """One velocity command (3,) NED in m/s."""
    return action_to_velocity_batch(scenario, np.asarray(action), v_max_m_s)[0]


def metadata(scenario: Scenario) -> dict[str, str]:
    """The contract as string key/values, for ONNX metadata and flight logs."""
    c = CONSTANTS
    return {
        "kfrl.contract_version": c.version,
        "kfrl.scenario": scenario.name,
        "kfrl.thesis_scenario": scenario.thesis_name,
        "kfrl.obs_layout": ",".join(scenario.obs_layout),
        "kfrl.obs_dim": str(scenario.obs_dim),
        "kfrl.act_dim": str(scenario.act_dim),
        "kfrl.actions": scenario.actions,
        "kfrl.dt_s": repr(c.dt_s),
        "kfrl.v_max_m_s": repr(c.v_max_m_s),
        "kfrl.pos_scale_m": repr(c.pos_scale_m),
        "kfrl.vel_scale_m_s": repr(c.vel_scale_m_s),
    }


# ---------------------------------------------------------------------------------------------
# Per-tick fast paths: the same arithmetic on plain floats, for the daemon's one observation per
# tick (numpy's ~1 us per call on (1, 3) arrays is most of the cost there). Bit-identical to the
# batched functions above (tests/onboard/test_contract.py checks it); training keeps using those.


def observation_scalar(
    scenario: Scenario, rel_pos_m: Sequence[float], rel_vel_m_s: Sequence[float] | None = None
) -> np.ndarray:
    """:func:`observation` for plain 3-sequences of floats; same float32 result, same errors."""
    if len(rel_pos_m) != 3:
        raise ContractError(f"rel_pos_m: expected shape (1, 3), got ({len(rel_pos_m)},)")
    n = scenario.n_dims
    vals = [float(rel_pos_m[i]) / POS_SCALE_M for i in range(n)]
    if scenario.gates == "dynamic":
        if rel_vel_m_s is None:
            raise ContractError("rel_vel_m_s: dynamic-gate scenarios need the relative velocity")
        if len(rel_vel_m_s) != 3:
            raise ContractError(f"rel_vel_m_s: expected shape (1, 3), got ({len(rel_vel_m_s)},)")
        vals.extend(float(rel_vel_m_s[i]) / VEL_SCALE_M_S for i in range(1, n))
    if not all(math.isfinite(x) for x in vals):
        raise ContractError("observation: non-finite input")
    # Clip in float64, then one rounding to float32: what np.clip(...).astype(float32) does.
    return np.array([min(max(x, -1.0), 1.0) for x in vals], dtype=np.float32)


def action_to_velocity_scalar(
    scenario: Scenario, action: Sequence[float], v_max_m_s: float = V_MAX_M_S
) -> tuple[float, float, float]:
    """:func:`action_to_velocity` for one continuous action given as ``n_dims`` floats. Discrete
    scenarios and other lengths go through the batched function (same errors)."""
    n = scenario.n_dims
    if scenario.actions == "discrete" or len(action) != n:
        v = action_to_velocity(scenario, np.asarray(action), v_max_m_s)
        return (float(v[0]), float(v[1]), float(v[2]))
    a = [float(x) for x in action]
    if all(math.isfinite(x) for x in a):
        a = [min(max(x, -1.0), 1.0) for x in a]
    else:
        a = [0.0] * n
    sq = a[0] * a[0]
    for i in range(1, n):  # np.linalg.norm(axis=1) sums the squares left to right
        sq += a[i] * a[i]
    norm = math.sqrt(sq)
    out = [0.0, 0.0, 0.0]
    if norm >= MIN_ACTION_NORM:
        for i in range(n):
            out[i] = a[i] / norm * v_max_m_s
    return (out[0], out[1], out[2])
