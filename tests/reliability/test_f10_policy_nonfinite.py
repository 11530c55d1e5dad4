"""F10: the policy outputs NaN every tick: zero velocity each time, K in a row -> Hold."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard import daemon
from onboard.contract import DT_S

from ._flight import assert_setpoints_safe, fly, is_zero

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def test_F10_policy_nonfinite(tmp_path: Path, model_paths, caplog) -> None:
    f = fly(tmp_path, model_paths["nan"], seed=2)
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "hold:policy_nonfinite"
    k = f.daemon.cfg.limits.max_nonfinite_actions
    # The tick also runs before the flight (trackers lock before arming): those are counted
    # too, but only the flight's streak leads to the Hold.
    assert f.daemon.summary(f.code)["nonfinite_actions"] >= k
    begin, finish = f.events("begin_flight")[0], f.events("finish")[0]
    assert finish["t"] - begin["t"] <= (k + 1) * DT_S + 0.05
    ticks = [r for r in f.records() if r.get("kind") == "tick" and r["phase"] == "fly"]
    assert [r["reason"] for r in ticks] == ["policy_nonfinite"] * k  # counted, K, then Hold
    assert all(r["sp"] == [0.0, 0.0, 0.0] for r in ticks)
    assert f.setpoints and all(is_zero(sp) for sp in f.setpoints)  # never a NaN at the vehicle
    assert_setpoints_safe(f.setpoints)
    assert not f.offboard_requests_after(finish["t"])
    assert f.final_mode == "HOLD"
    assert "flight ended by failsafe: hold:policy_nonfinite" in caplog.text
