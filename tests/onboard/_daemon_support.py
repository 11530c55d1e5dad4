"""Shared pieces of the daemon integration tests: the mock as a subprocess, models, configs."""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

from onboard.config import FailsafeConfig, FlightConfig, TimeoutsConfig
from onboard.demo import Mock, flight_config
from sitl.control import MockControl

from .pursuit_model import build_pursuit_onnx

# Short bounds: a test that waits is a test that failed.
FAST_TIMEOUTS = TimeoutsConfig(connect_s=10.0, ready_s=10.0, params_s=10.0, track_wait_s=8.0,
                               arm_s=5.0, takeoff_s=15.0, offboard_s=3.0, mode_s=5.0,
                               flight_s=25.0)


def models(directory: Path) -> dict[str, Path]:
    return {
        "pursuit": build_pursuit_onnx(directory / "pursuit.onnx"),
        "nan": build_pursuit_onnx(directory / "nan.onnx", nan="band"),
        "nan_always": build_pursuit_onnx(directory / "nan_always.onnx", nan="always"),
    }


@contextlib.contextmanager
def running_mock(out: Path, seed: int = 0, camera: str = "frames",
                 extra: list[str] | None = None) -> Iterator[Mock]:
    m = Mock(out, seed=seed, camera=camera, extra=extra)
    try:
        m.wait_ready()
        yield m
    finally:
        m.stop()


# The watchdog limit of the test flights that are not about the watchdog. The product's is 2
# periods (F3: zero velocity within two control periods), and the tests that check it, F3 in
# process and through the CLI, set it back (``DEFAULT_WATCHDOG_PERIODS``); the GC test times
# the collections itself against that limit.
# Everywhere else 5 periods: on this shared VM the daemon's process (the watchdog thread with
# it) was seen paused 107-175 ms in two of four full runs, with no collection and no slow log
# flush in those flights (docs/safety.md, Known gaps); at 2 periods such a pause ends a test
# flight in a (correct) watchdog Hold that has nothing to do with what the test checks.
TEST_WATCHDOG_PERIODS = 5.0
DEFAULT_WATCHDOG_PERIODS = FailsafeConfig().watchdog_periods


def config_for(mock: Mock, model: Path, out: Path, source: str = "udp-frames",
               **plan: Any) -> FlightConfig:
    plan.setdefault("after_last_gate", "hold")
    cfg = flight_config(mock.ready["api_port"], mock.camera_port, model, out, source, **plan)
    return replace(cfg, timeouts=FAST_TIMEOUTS,
                   failsafe=replace(cfg.failsafe, watchdog_periods=TEST_WATCHDOG_PERIODS))


def with_product_watchdog(cfg: FlightConfig) -> FlightConfig:
    """For the tests of the watchdog itself: the limit the product flies with."""
    return replace(cfg, failsafe=replace(cfg.failsafe, watchdog_periods=DEFAULT_WATCHDOG_PERIODS))


def write_toml(cfg: FlightConfig, path: Path) -> Path:
    """The subset of a FlightConfig the process tests need, as a flight TOML."""
    t = cfg.timeouts
    path.write_text(f"""
[link]
url = "{cfg.link.url}"
[camera]
source = "{cfg.camera.source}"
port = {cfg.camera.port}
[model]
path = "{cfg.model_path}"
[timeouts]
connect_s = {t.connect_s}
ready_s = {t.ready_s}
params_s = {t.params_s}
track_wait_s = {t.track_wait_s}
arm_s = {t.arm_s}
takeoff_s = {t.takeoff_s}
offboard_s = {t.offboard_s}
mode_s = {t.mode_s}
flight_s = {t.flight_s}
[failsafe]
watchdog_periods = {cfg.failsafe.watchdog_periods}
[plan]
after_last_gate = "{cfg.plan.after_last_gate}"
on_signal = "{cfg.plan.on_signal}"
[log]
dir = "{cfg.log_dir}"
""")
    return path


def truth(mock: Mock) -> dict[str, Any]:
    with MockControl(mock.control_port) as ctl:
        return ctl.ground_truth()


def setpoints(mock: Mock) -> list[dict[str, Any]]:
    with MockControl(mock.control_port) as ctl:
        return ctl.setpoints()


def forward_passes(t: dict[str, Any]) -> dict[int, dict[str, Any]]:
    """First pass of each gate: forward along its normal, within the reach radius (the ground
    truth's ``outcome``; off-centre and backward crossings are not passes)."""
    out: dict[int, dict[str, Any]] = {}
    for p in t["gate_passes"]:
        if p["outcome"] == "passed" and p["gate_index"] not in out:
            out[p["gate_index"]] = p
    return out


def velocity_setpoints_finite(sps: list[dict[str, Any]]) -> bool:
    return all(all(isinstance(sp[k], float | int) and math.isfinite(sp[k])
                   for k in ("vx_m_s", "vy_m_s", "vz_m_s")) for sp in sps)


def wait_for(pred, timeout_s: float, what: str, poll_s: float = 0.05) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(poll_s)
    raise TimeoutError(f"{what} not within {timeout_s} s")
