"""F16: the position estimate drifts towards a face of the course box (the mock's ``drift``):
the soft fence limits the speed towards each face to sqrt(2 a (d - margin)), and the breach
(of the box, as the vehicle's own estimate says) leads to Hold."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from onboard import daemon

from ._flight import assert_setpoints_safe, fly, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def _fence_ok(pos: list[float], sp: list[float], lo, hi, a: float, margin: float) -> bool:
    """Every setpoint component at most sqrt(2 a (d - margin)), d the distance to the face it
    heads for (a zero component heads for none and always passes)."""
    p, v = np.asarray(pos), np.asarray(sp)
    room_m = np.where(v > 0.0, np.asarray(hi) - p, p - np.asarray(lo)) - margin
    return bool(np.all(np.abs(v) <= np.sqrt(2.0 * a * np.maximum(room_m, 0.0)) + 1e-9))


def test_F16_geofence(tmp_path: Path, model_paths, caplog) -> None:
    def drift(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(0.5)
        marks["drift"] = ctl.status()["time_s"]
        ctl.drift([0.0, 2.5, 0.0])

    f = fly(tmp_path, model_paths["pursuit"], seed=2, fault=drift, settle_s=1.0)
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "hold:geofence_breach"
    sc = f.daemon.setup.safety_cfg
    ticks = [r for r in f.records() if r.get("kind") == "tick" and r["phase"] == "fly"]
    assert all(_fence_ok(r["pos"], r["sp"], sc.world_min_m, sc.world_max_m, sc.brake_accel_m_s2,
                         sc.geofence_margin_m) for r in ticks)
    fenced = [r for r in ticks if r["reason"] == "fenced"]
    assert fenced, "the soft fence never had to brake"
    assert ticks[-1]["reason"] == "geofence_breach" and ticks[-1]["sp"] == [0.0, 0.0, 0.0]
    assert ticks[-1]["pos"][1] > sc.world_max_m[1]
    hold = [m for m in f.modes_after(f.marks["drift"]) if m["to"] == "HOLD"]
    assert hold and hold[0]["reason"] == "command"
    assert not f.offboard_requests_after(f.marks["drift"])
    assert f.final_mode == "HOLD"
    assert_setpoints_safe(f.setpoints)
    assert "flight ended by failsafe: hold:geofence_breach" in caplog.text
