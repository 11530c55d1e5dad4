"""The gate world and the vehicle's velocity response, shared by the training env and the mock.

Torch-free and batched: every array has a leading dimension N (N = 1 for the mock), so the
vectorised training env and the mocked PX4 run exactly the same code.

Gates. A dynamic gate is an inverted pendulum swinging in its own plane about its pivot::

    c(t) = pivot + R(heading, tilt) (0, L sin θ, -L cos θ),    θ(t) = Θ sin(ω t + φ)

with L, Θ, φ, ω drawn per episode from the course's ranges (``onboard/gateframe.py``). For a
gate facing north (schema v1, heading = tilt = 0) this is ``pivot + L (0, sin θ, -cos θ)``, the
y-z plane, computed by that formula directly so v1 worlds stay bit for bit what they were. A
static gate has Θ = 0 and the middle of the rod-length range (a v2 ``centre_m`` gate: rod 0). The
2D world keeps the y part only (z of the drone is never changed there).

Vehicle. ``dynamics="kinematic"`` is the thesis' model: the velocity equals the command.
``dynamics="px4"`` reproduces the real PX4 SIH velocity step response measured in offboard
(shared/notes/MAVSDK4_AND_PX4_FACTS.md): a dead time, then per axis a critically damped
second-order "fast" mode plus a first-order "slow" mode whose gains add up to less than one (PX4's
steady-state tracking error), with the horizontal acceleration clipped at ``MPC_ACC_HOR``. The
modes are discretised exactly for a command held over a step, so the response does not depend on
the step length (0.05 s in training, 0.01 s in the mock).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from onboard import gateframe
from onboard.course import Course, bundled_course_names, load_bundled_course, load_course

GRAVITY_M_S2 = 9.80665


# ---------------------------------------------------------------------------------------------
# Gates


@dataclass
class GateMotions:
    """Swing parameters of G gates in N worlds, arrays of shape (N, G) ((N, G, 3) for pivots).

    ``heading_rad`` and ``tilt_rad`` (default zero: v1's gates facing north) orient each gate's
    plane; ``oriented`` is false while they are all zero, and the v1 formulas are used then."""

    pivot_m: np.ndarray
    rod_length_m: np.ndarray
    amplitude_rad: np.ndarray
    omega_rad_s: np.ndarray
    phase_rad: np.ndarray
    heading_rad: np.ndarray | None = None
    tilt_rad: np.ndarray | None = None

    def __post_init__(self) -> None:
        shape = self.rod_length_m.shape
        if self.heading_rad is None:
            self.heading_rad = np.zeros(shape)
        if self.tilt_rad is None:
            self.tilt_rad = np.zeros(shape)

    @property
    def n(self) -> int:
        return int(self.rod_length_m.shape[0])

    @property
    def oriented(self) -> bool:
        """Any gate not facing north upright (checked per call: ``assign`` may change it)."""
        return bool(np.any(self.heading_rad) or np.any(self.tilt_rad))

    def angle_rad(self, t_s: np.ndarray | float) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1, 1)
        return self.amplitude_rad * np.sin(self.omega_rad_s * t + self.phase_rad)

    def centres_m(self, t_s: np.ndarray | float) -> np.ndarray:
        """Gate centres (N, G, 3) at times ``t_s`` (scalar or (N,))."""
        th = self.angle_rad(t_s)
        if self.oriented:
            return gateframe.swing_centre_m(self.pivot_m, self.heading_rad, self.tilt_rad,
                                            self.rod_length_m, th)
        out = self.pivot_m.copy()
        out[..., 1] += self.rod_length_m * np.sin(th)
        out[..., 2] -= self.rod_length_m * np.cos(th)
        return out

    def velocities_m_s(self, t_s: np.ndarray | float) -> np.ndarray:
        """Gate centre velocities (N, G, 3)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1, 1)
        if self.oriented:
            return gateframe.swing_velocity_m_s(self.heading_rad, self.tilt_rad,
                                                self.rod_length_m, self.amplitude_rad,
                                                self.omega_rad_s, self.phase_rad, t)
        phase = self.omega_rad_s * t + self.phase_rad
        th = self.amplitude_rad * np.sin(phase)
        th_dot = self.amplitude_rad * self.omega_rad_s * np.cos(phase)
        out = np.zeros_like(self.pivot_m)
        out[..., 1] = self.rod_length_m * np.cos(th) * th_dot
        out[..., 2] = self.rod_length_m * np.sin(th) * th_dot
        return out

    def rotations(self, t_s: np.ndarray | float) -> np.ndarray:
        """Gate-to-world rotations (N, G, 3, 3) at times ``t_s``, the swing included: what the
        markers turn with (``gateframe.rotation``; heading = tilt = 0 gives v1's Rx(θ))."""
        return gateframe.rotation(self.heading_rad, self.tilt_rad, self.angle_rad(t_s))

    def select(self, idx: np.ndarray) -> GateMotions:
        return GateMotions(*(getattr(self, f)[idx] for f in _GATE_FIELDS))

    def assign(self, mask: np.ndarray, other: GateMotions) -> None:
        """Overwrite the worlds where ``mask`` is true with ``other`` (of mask.sum() worlds)."""
        for f in _GATE_FIELDS:
            getattr(self, f)[mask] = getattr(other, f)


_GATE_FIELDS = ("pivot_m", "rod_length_m", "amplitude_rad", "omega_rad_s", "phase_rad",
                "heading_rad", "tilt_rad")


def load_sitl_course(spec: str | Path | None) -> Course:
    """The course the mock flies: None = the bundled v1 default, a bundled name (``thesis``,
    ``slalom``, ``loop``, ...) unless a file of that name exists, else a TOML path. Any gate pose
    is accepted (v2 geometry): the mock's world, camera and ground truth fly every pose."""
    if spec is None:
        return load_course()
    if str(spec) in bundled_course_names() and not Path(spec).is_file():
        return load_bundled_course(str(spec), v2_geometry=True)
    return load_course(spec, v2_geometry=True)


def sample_gates(
    course: Course,
    rng: np.random.Generator,
    n: int = 1,
    dynamic: bool = True,
    omega_rad_s: float | None = None,
) -> GateMotions:
    """Draw the swing of every gate for ``n`` episodes. ``omega_rad_s`` fixes ω (speed sweeps)."""
    g = len(course.gates)
    pivot = np.broadcast_to(np.array([gt.pivot_m for gt in course.gates]), (n, g, 3)).copy()

    def draw(attr: str) -> np.ndarray:
        lo = np.array([getattr(gt, attr)[0] for gt in course.gates])
        hi = np.array([getattr(gt, attr)[1] for gt in course.gates])
        return lo + (hi - lo) * rng.random((n, g))

    if dynamic:
        rod = draw("rod_length_m")
        amp = draw("amplitude_rad")
        omega = draw("omega_rad_s") if omega_rad_s is None else np.full((n, g), omega_rad_s)
        phase = draw("phase_rad")
    else:
        mid = np.array([sum(gt.rod_length_m) / 2 for gt in course.gates])
        rod = np.broadcast_to(mid, (n, g)).copy()
        amp = np.zeros((n, g))
        omega = np.zeros((n, g))
        phase = np.zeros((n, g))
    heading = np.broadcast_to(np.array([gt.heading_rad for gt in course.gates]), (n, g)).copy()
    tilt = np.broadcast_to(np.array([gt.tilt_rad for gt in course.gates]), (n, g)).copy()
    return GateMotions(pivot, rod, amp, omega, phase, heading, tilt)


def sample_starts(
    course: Course, rng: np.random.Generator, n: int = 1, random: bool = True
) -> np.ndarray:
    """Drone start positions (n, 3): the fixed point, or uniform in the start region."""
    if not random:
        return np.broadcast_to(np.array(course.start.fixed_m), (n, 3)).copy()
    lo = np.array(course.start.random.min_m)
    hi = np.array(course.start.random.max_m)
    return lo + (hi - lo) * rng.random((n, 3))


# ---------------------------------------------------------------------------------------------
# Vehicle


@dataclass(frozen=True)
class AxisResponse:
    """One axis' velocity response to a step command (see the module docstring)."""

    omega_n_rad_s: float  # natural frequency of the critically damped fast mode
    gain_fast: float
    gain_slow: float
    tau_slow_s: float


@dataclass(frozen=True)
class VehicleParams:
    """A PX4-like multicopter's velocity response. Defaults are fitted to the real PX4 SIH step
    response (north 0 -> 2 m/s, east 0 -> 3 m/s; vertical from its 63 % / 90 % times)."""

    dead_time_s: float = 0.15
    north: AxisResponse = AxisResponse(3.59, 0.634, 0.154, 0.29)
    east: AxisResponse = AxisResponse(3.41, 0.433, 0.358, 0.43)
    down: AxisResponse = AxisResponse(8.0, 0.0, 1.0, 0.27)
    acc_max_h_m_s2: float = 3.0  # MPC_ACC_HOR
    vel_max_h_m_s: float = 12.0  # MPC_XY_VEL_MAX
    vel_max_up_m_s: float = 3.0  # MPC_Z_VEL_MAX_UP
    vel_max_down_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN

    def with_limits_from_params(self, params: dict[str, float]) -> VehicleParams:
        """Take the speed and acceleration limits from PX4 parameters where present."""
        return replace(
            self,
            acc_max_h_m_s2=float(params.get("MPC_ACC_HOR", self.acc_max_h_m_s2)),
            vel_max_h_m_s=float(params.get("MPC_XY_VEL_MAX", self.vel_max_h_m_s)),
            vel_max_up_m_s=float(params.get("MPC_Z_VEL_MAX_UP", self.vel_max_up_m_s)),
            vel_max_down_m_s=float(params.get("MPC_Z_VEL_MAX_DN", self.vel_max_down_m_s)),
        )


@dataclass(frozen=True)
class Randomisation:
    """Domain randomisation: each factor multiplies the default, drawn uniformly per episode."""

    dead_time_s: tuple[float, float] = (0.10, 0.25)
    omega_scale: tuple[float, float] = (0.8, 1.25)
    gain_scale: tuple[float, float] = (0.9, 1.1)
    tau_scale: tuple[float, float] = (0.8, 1.25)


NO_RANDOMISATION = None


class VehicleBatch:
    """N vehicles' position and velocity under velocity commands, stepped with a fixed ``dt_s``.

    ``dynamics="kinematic"``: velocity = command (the thesis). ``dynamics="px4"``: the PX4-like
    response. Parameters are per vehicle so that each episode can be randomised.
    """

    def __init__(
        self,
        n: int,
        dt_s: float,
        dynamics: str = "px4",
        params: VehicleParams | None = None,
        randomisation: Randomisation | None = None,
        max_dead_time_s: float = 0.5,
    ) -> None:
        if dynamics not in ("kinematic", "px4"):
            raise ValueError(f"dynamics: must be 'kinematic' or 'px4', got {dynamics!r}")
        if not 0.0 < dt_s <= 1.0:
            raise ValueError(f"dt_s: must be in (0, 1], got {dt_s}")
        self.n = n
        self.dt_s = float(dt_s)
        self.dynamics = dynamics
        self.base = params or VehicleParams()
        self.randomisation = randomisation
        self._k_max = math.ceil(max_dead_time_s / dt_s) + 1
        self.pos_m = np.zeros((n, 3))
        self.vel_m_s = np.zeros((n, 3))
        self._fast = np.zeros((n, 3))
        self._fast_rate = np.zeros((n, 3))
        self._slow = np.zeros((n, 3))
        self._hist = np.zeros((n, self._k_max, 3))  # ring buffer of past commands
        self._head = 0
        self._delay_steps = np.zeros(n, dtype=np.int64)
        self._wn = np.zeros((n, 3))
        self._g_fast = np.zeros((n, 3))
        self._g_slow = np.zeros((n, 3))
        self._tau = np.ones((n, 3))
        self._acc_max = np.zeros(n)
        self._rng = np.random.default_rng(0)
        self._set_params(np.ones(n, dtype=bool))

    def _set_params(self, mask: np.ndarray, rng: np.random.Generator | None = None) -> None:
        b = self.base
        m = int(mask.sum())
        wn = np.array([b.north.omega_n_rad_s, b.east.omega_n_rad_s, b.down.omega_n_rad_s])
        gf = np.array([b.north.gain_fast, b.east.gain_fast, b.down.gain_fast])
        gs = np.array([b.north.gain_slow, b.east.gain_slow, b.down.gain_slow])
        tau = np.array([b.north.tau_slow_s, b.east.tau_slow_s, b.down.tau_slow_s])
        dead = np.full(m, b.dead_time_s)
        wn_s = np.ones((m, 1))
        g_s = np.ones((m, 1))
        tau_s = np.ones((m, 1))
        r = self.randomisation
        if r is not None and rng is not None:
            dead = rng.uniform(*r.dead_time_s, size=m)
            wn_s = rng.uniform(*r.omega_scale, size=(m, 1))
            g_s = rng.uniform(*r.gain_scale, size=(m, 1))
            tau_s = rng.uniform(*r.tau_scale, size=(m, 1))
        self._wn[mask] = wn * wn_s
        # Keep the total gain below one: PX4 never overshoots its steady state in the table.
        self._g_fast[mask] = np.minimum(gf * g_s, 1.0)
        self._g_slow[mask] = np.minimum(gs * g_s, 1.0 - self._g_fast[mask])
        self._tau[mask] = tau * tau_s
        self._delay_steps[mask] = np.clip(np.rint(dead / self.dt_s).astype(np.int64), 0, self._k_max - 1)
        self._acc_max[mask] = b.acc_max_h_m_s2

    def reset(
        self,
        mask: np.ndarray,
        pos_m: np.ndarray,
        rng: np.random.Generator | None = None,
        vel_m_s: np.ndarray | None = None,
    ) -> None:
        """Place the vehicles where ``mask`` is true at ``pos_m`` (mask.sum(), 3), at rest (or at
        ``vel_m_s``, holding that velocity as if it had been commanded for a long time)."""
        mask = np.asarray(mask, dtype=bool)
        self.pos_m[mask] = pos_m
        v = np.zeros((int(mask.sum()), 3)) if vel_m_s is None else np.asarray(vel_m_s, dtype=float)
        self._set_params(mask, rng)
        self.vel_m_s[mask] = v
        gsum = self._g_fast[mask] + self._g_slow[mask]
        cmd = np.divide(v, gsum, out=np.zeros_like(v), where=gsum > 0)
        self._fast[mask] = self._g_fast[mask] * cmd
        self._fast_rate[mask] = 0.0
        self._slow[mask] = self._g_slow[mask] * cmd
        self._hist[mask] = cmd[:, None, :]

    def set_limits(self, params: dict[str, float]) -> None:
        """Take new speed and acceleration limits from PX4 parameters (a parameter set in
        flight, as on PX4); the velocity response and its state are kept."""
        self.base = self.base.with_limits_from_params(params)
        self._acc_max[:] = self.base.acc_max_h_m_s2

    def clamp_command(self, cmd_m_s: np.ndarray) -> np.ndarray:
        """The autopilot's own speed limits (MPC_XY_VEL_MAX, MPC_Z_VEL_MAX_UP/DN)."""
        b = self.base
        c = np.array(cmd_m_s, dtype=np.float64, copy=True)
        h = np.linalg.norm(c[:, :2], axis=1)
        scale = np.where(h > b.vel_max_h_m_s, b.vel_max_h_m_s / np.maximum(h, 1e-12), 1.0)
        c[:, :2] *= scale[:, None]
        c[:, 2] = np.clip(c[:, 2], -b.vel_max_up_m_s, b.vel_max_down_m_s)
        return c

    def step(self, cmd_m_s: np.ndarray) -> None:
        """Advance all vehicles by ``dt_s`` with velocity commands (N, 3) NED."""
        cmd = self.clamp_command(np.asarray(cmd_m_s, dtype=np.float64).reshape(self.n, 3))
        v_old = self.vel_m_s.copy()
        if self.dynamics == "kinematic":
            # The thesis: every step moves the drone by exactly one command's worth.
            self.vel_m_s = cmd
            self.pos_m = self.pos_m + cmd * self.dt_s
            return
        self._head = (self._head + 1) % self._k_max
        self._hist[:, self._head] = cmd
        u = self._hist[np.arange(self.n), (self._head - self._delay_steps) % self._k_max]
        self._advance_modes(u)
        v_new = self._fast + self._slow
        # Acceleration limit (horizontal), applied to the modes alike so they stay consistent.
        dv = v_new - v_old
        dv_h = np.linalg.norm(dv[:, :2], axis=1)
        lim = self._acc_max * self.dt_s
        over = dv_h > lim
        if np.any(over):
            k = np.ones(self.n)
            k[over] = lim[over] / dv_h[over]
            for arr, old in ((self._fast, self._fast_prev), (self._slow, self._slow_prev)):
                arr[:, :2] = old[:, :2] + (arr[:, :2] - old[:, :2]) * k[:, None]
            self._fast_rate[over, :2] *= k[over, None]
            v_new = self._fast + self._slow
        self.vel_m_s = v_new
        # Trapezoidal position update: exact for a linear change of velocity over the step.
        self.pos_m = self.pos_m + 0.5 * (v_old + self.vel_m_s) * self.dt_s

    def _advance_modes(self, u: np.ndarray) -> None:
        dt = self.dt_s
        self._fast_prev = self._fast.copy()
        self._slow_prev = self._slow.copy()
        wn = self._wn
        # Critically damped 2nd order towards g_fast * u, exact for u held over the step.
        e0 = self._fast - self._g_fast * u
        r0 = self._fast_rate
        decay = np.exp(-wn * dt)
        a = r0 + wn * e0
        self._fast = self._g_fast * u + (e0 + a * dt) * decay
        self._fast_rate = (r0 - wn * a * dt) * decay
        # First order towards g_slow * u.
        target = self._g_slow * u
        self._slow = target + (self._slow - target) * np.exp(-dt / self._tau)


@dataclass
class StepResponse:
    """A velocity step response sampled at ``t_s``: handy for tests and the mock's self-check."""

    t_s: np.ndarray
    vel_m_s: np.ndarray = field(repr=False)


def step_response(
    axis: int, step_m_s: float, t_s: np.ndarray, dt_s: float = 0.01, params: VehicleParams | None = None
) -> StepResponse:
    """Velocity along ``axis`` after a step command at t = 0 from rest."""
    veh = VehicleBatch(1, dt_s, "px4", params)
    veh.reset(np.ones(1, dtype=bool), np.zeros((1, 3)))
    cmd = np.zeros((1, 3))
    cmd[0, axis] = step_m_s
    t_end = float(np.max(t_s))
    n_steps = round(t_end / dt_s) + 1
    times = np.arange(1, n_steps + 1) * dt_s
    vs = np.empty(n_steps)
    for i in range(n_steps):
        veh.step(cmd)
        vs[i] = veh.vel_m_s[0, axis]
    return StepResponse(np.asarray(t_s), np.interp(t_s, times, vs))
