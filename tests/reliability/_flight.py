"""One daemon flight against the mock PX4 with a fault injected from a side thread, and the
checks every fault row makes on what the mock received (setpoints) and did (modes, truth)."""

from __future__ import annotations

import itertools
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from onboard import daemon, flightlog, params
from onboard.config import FlightConfig
from onboard.demo import Mock
from sitl.control import MockControl
from tests.onboard._daemon_support import config_for, running_mock, wait_for

LIMITS = params.velocity_limits(params.load_params(None))
V_MAX_M_S = 3.0  # contract.V_MAX_M_S; the daemon refuses a config that differs


@dataclass
class Flight:
    code: int
    daemon: daemon.Daemon
    setpoints: list[dict[str, Any]]
    truth: dict[str, Any]
    marks: dict[str, float] = field(default_factory=dict)  # mock times the fault thread noted
    log_dir: Path | None = None

    def records(self) -> list[dict[str, Any]]:
        assert self.log_dir is not None
        return flightlog.read_log(self.log_dir)[1]

    def events(self, name: str) -> list[dict[str, Any]]:
        return [r for r in self.records() if r.get("event") == name]

    def modes_after(self, t_s: float) -> list[dict[str, Any]]:
        return [m for m in self.truth["mode_changes"] if m["t_s"] > t_s]

    def offboard_requests_after(self, t_s: float) -> list[dict[str, Any]]:
        return [m for m in self.modes_after(t_s) if m["to"] == "OFFBOARD"]

    @property
    def final_mode(self) -> str:
        return self.truth["final"]["mode"] if "final" in self.truth else self.truth["mode"]


def wait_offboard(ctl: MockControl, timeout_s: float = 30.0) -> float:
    """Block until the mock is in OFFBOARD; returns the mock's time then."""
    wait_for(lambda: ctl.status()["mode"] == "OFFBOARD", timeout_s, "offboard")
    return float(ctl.status()["time_s"])


def fly(tmp: Path, model: Path, *, seed: int = 0,
        fault: Callable[[Mock, MockControl, dict[str, float]], None] | None = None,
        tweak: Callable[[FlightConfig], FlightConfig] | None = None,
        log_dir: Path | None = None, mock_extra: list[str] | None = None,
        settle_s: float = 0.5, camera: str = "detections",
        before: Callable[[Mock, MockControl], None] | None = None, **daemon_kw: Any) -> Flight:
    """Fly the detections path with ``fault(mock, ctl, marks)`` running in a thread
    (``before(mock, ctl)`` runs first, synchronously: faults that must be there at connect)."""
    log_dir = log_dir or tmp / "log"
    with running_mock(tmp / "mock", seed=seed, camera=camera, extra=mock_extra) as mock:
        if before is not None:
            with MockControl(mock.control_port) as ctl:
                before(mock, ctl)
        cfg = config_for(mock, model, tmp, "udp-detections")
        cfg = replace(cfg, timeouts=replace(cfg.timeouts, mode_s=2.0))
        if tweak is not None:
            cfg = tweak(cfg)
        marks: dict[str, float] = {}
        errors: list[BaseException] = []

        def run_fault() -> None:
            try:
                with MockControl(mock.control_port) as ctl:
                    assert fault is not None
                    fault(mock, ctl, marks)
            except BaseException as e:  # reported by the test, not lost in the thread
                errors.append(e)

        th = threading.Thread(target=run_fault, daemon=True) if fault else None
        if th is not None:
            th.start()
        code, d = daemon.run(cfg, log_dir=log_dir, **daemon_kw)
        if th is not None:
            th.join(timeout=15)
        if settle_s:
            import time

            time.sleep(settle_s)  # anything still in flight from the daemon arrives by now
        with MockControl(mock.control_port) as ctl:
            sps = ctl.setpoints()
            truth = ctl.ground_truth()
            truth["final"] = ctl.status()
    assert not errors, f"fault thread failed: {errors[0]!r}"
    return Flight(code, d, sps, truth, marks, log_dir)


def assert_setpoints_safe(sps: list[dict[str, Any]]) -> None:
    """Every velocity setpoint the mock received is finite and inside firmware_params."""
    vh_max = min(V_MAX_M_S, LIMITS.xy_m_s) + 1e-6
    for sp in sps:
        v = (sp["vx_m_s"], sp["vy_m_s"], sp["vz_m_s"])
        assert all(isinstance(x, int | float) and math.isfinite(x) for x in v), sp
        assert math.hypot(v[0], v[1]) <= vh_max, sp
        assert -LIMITS.up_m_s - 1e-6 <= v[2] <= LIMITS.down_m_s + 1e-6, sp


def is_zero(sp: dict[str, Any]) -> bool:
    return sp["vx_m_s"] == sp["vy_m_s"] == sp["vz_m_s"] == 0.0


def tick_intervals_ms(sps: list[dict[str, Any]], t0_s: float, t1_s: float,
                      stamp: str = "t_kernel_s") -> list[float]:
    """Arrival intervals of each *new* setpoint value at the mock between t0 and t1 (MAVSDK's
    own 20 Hz re-send repeats the last value and is filtered out by taking first arrivals).
    ``stamp``: ``t_kernel_s`` = when each reached the mock's socket (the kernel's receive
    timestamp: the sender's timing), ``t_s`` = when the mock read it (adds the mock's own
    scheduling delay, large when it shares loaded cores)."""
    firsts: list[float] = []
    last = None
    for sp in sps:
        if not t0_s <= sp["t_s"] <= t1_s:
            continue
        v = (sp["vx_m_s"], sp["vy_m_s"], sp["vz_m_s"])
        if v != last:
            firsts.append(sp[stamp])
            last = v
    return [(b - a) * 1e3 for a, b in itertools.pairwise(firsts)]


def burners(n: int = 2) -> list[Any]:
    """``n`` busy-loop processes at normal priority (stop them with ``stop_burners``)."""
    import subprocess
    import sys

    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def stop_burners(procs: list[Any]) -> None:
    for p in procs:
        p.terminate()
    for p in procs:
        p.wait(timeout=5)


def prioritise(pid: int, nice: int = -10) -> bool:
    """Renice every thread of ``pid`` (Linux nice is per thread). The mock stands in for PX4,
    which runs on its own microcontroller, not on the companion computer's loaded cores: a
    load test gives it priority so that its arrival stamps measure the daemon, not the mock's
    own starvation. False where not permitted (not root)."""
    import os

    try:
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
    except (PermissionError, FileNotFoundError, ProcessLookupError):
        return False
    return True
