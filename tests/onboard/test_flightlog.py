"""Flight log: replay reproduces setpoints exactly; a full disk degrades to one warning; plot."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np
import pytest

from onboard import flightlog
from onboard.course import load_course
from onboard.estimation import TrackerConfig
from onboard.params import load_params, velocity_limits
from onboard.pipeline import Measurement, Pipeline
from onboard.safety import Safety, SafetyConfig

pytest.importorskip("onnx")  # the pursuit model is built with onnx.helper (tests only)
from .pursuit_model import build_pursuit_onnx
from onboard.policy import OnnxPolicy


def _fly_synthetic(tmp_path: Path, n_ticks: int = 120, seed: int = 3) -> Path:
    """A pipeline flown on synthetic detections with noise and dropouts, logged as the daemon
    logs it (same header and tick record functions)."""
    course = load_course(None)
    model = build_pursuit_onnx(tmp_path / "pursuit.onnx")
    policy = OnnxPolicy(model)
    scfg = SafetyConfig.from_box(course.world, velocity_limits(load_params(None)), 3.0)
    tcfg = TrackerConfig(dims=3, max_coast_s=1e4)
    pipe = Pipeline(course, policy.scenario, policy, Safety(scfg), tcfg, 3.0)
    log_dir = tmp_path / "log"
    hdr = flightlog.header_for(None, str(model), policy.sha256, policy.scenario.name, scfg, tcfg,
                               3.0, [g.x_m for g in course.gates])
    fl = flightlog.FlightLog(log_dir, hdr)
    rng = np.random.default_rng(seed)
    pos = np.array([0.0, 0.0, -2.5])
    vel = np.zeros(3)
    for k in range(n_ticks):
        t = 100.0 + 0.05 * k + rng.uniform(0, 0.002)  # jittered ticks, like a real loop
        if k == 10:
            pipe.begin_flight()
            fl.event(t, "begin_flight")
        meas = []
        for gi, gx in enumerate((8.0, 16.0)):
            if rng.random() < 0.7:
                z = (gx, 0.8 * math.sin(0.7 * t + gi), -2.5 + 0.1 * rng.standard_normal())
                meas.append(Measurement(gi, t - 0.03, z, float(np.linalg.norm(np.array(z) - pos))))
        out = pipe.tick(t, pos, vel, meas)
        fl.write(flightlog.tick_record(t, "fly", "OFFBOARD", pos, vel, meas, out, True))
        vel = 0.8 * vel + 0.2 * np.array(out.velocity_m_s)
        pos = pos + 0.05 * vel
    fl.close({"ticks": n_ticks})
    return log_dir


def test_replay_reproduces_every_setpoint_exactly(tmp_path: Path) -> None:
    log_dir = _fly_synthetic(tmp_path)
    res = flightlog.replay(log_dir)
    assert res["ticks"] == 120
    assert res["mismatches"] == 0
    summary = json.loads((log_dir / flightlog.SUMMARY_NAME).read_text())
    assert summary["ticks"] == 120


def test_replay_detects_a_changed_setpoint(tmp_path: Path) -> None:
    log_dir = _fly_synthetic(tmp_path)
    path = log_dir / flightlog.LOG_NAME
    lines = path.read_text().splitlines()
    k = next(i for i, ln in enumerate(lines) if '"kind":"tick"' in ln and i > 60)
    rec = json.loads(lines[k])
    rec["sp"][0] = rec["sp"][0] + 1e-12
    lines[k] = json.dumps(rec)
    path.write_text("\n".join(lines) + "\n")
    res = flightlog.replay(log_dir)
    assert res["mismatches"] == 1


def test_torn_last_line_is_skipped(tmp_path: Path) -> None:
    log_dir = _fly_synthetic(tmp_path, n_ticks=30)
    path = log_dir / flightlog.LOG_NAME
    path.write_text(path.read_text() + '{"kind":"tick","t":')
    header, records = flightlog.read_log(log_dir)
    assert header["format"] == flightlog.FORMAT
    assert sum(r["kind"] == "tick" for r in records) == 30


def test_disk_full_warns_once_and_keeps_going(tmp_path: Path, caplog) -> None:
    fl = flightlog.FlightLog(tmp_path / "log", {"x": 1}, flush_every=1)
    fl._f = open("/dev/full", "w", buffering=1)  # every write now hits ENOSPC
    with caplog.at_level(logging.WARNING, logger="onboard.flightlog"):
        for k in range(50):
            fl.write({"kind": "tick", "t": float(k)})
        fl.close({"done": True})
    assert fl.failed
    warnings = [r for r in caplog.records if "disabled" in r.getMessage()]
    assert len(warnings) == 1


def test_nan_is_written_as_null_and_read_back(tmp_path: Path) -> None:
    fl = flightlog.FlightLog(tmp_path / "log", {})
    fl.write({"kind": "tick", "v": [math.nan, 1.0, math.inf]})
    fl.close()
    _, recs = flightlog.read_log(tmp_path / "log")
    assert recs[0]["v"] == [None, 1.0, None]


def test_opencv_plot_writes_a_png(tmp_path: Path) -> None:
    import cv2

    from onboard.plot import plot_opencv

    log_dir = _fly_synthetic(tmp_path, n_ticks=60)
    out = plot_opencv(log_dir)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 100
    assert (img < 250).any()  # something was drawn
