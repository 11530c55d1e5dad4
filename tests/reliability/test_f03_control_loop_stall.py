"""F3: the control loop stalls (the event loop blocked for 1 s, the process alive): the watchdog
thread zeroes the velocity within two control periods, then Hold, while the loop is still stuck.
Or it raises (an exception in the tick, the process alive): the daemon zeroes the velocity at
once and ends in Hold, exit 10 ``control_error``.

The daemon runs in this process (``Faults.stall_at_s``, the hook behind ``--fault-stall-at-s``);
``tests/onboard/test_daemon_process.py`` runs the same fault through the CLI process."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from onboard import daemon
from onboard.contract import DT_S
from onboard.control import ControlLoop
from onboard.daemon import Faults

from tests.onboard._daemon_support import with_product_watchdog

from ._flight import assert_setpoints_safe, fly, is_zero

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

STALL_S = 1.0
POLL_AND_DELIVERY_S = 0.01 + 0.02  # watchdog poll + loopback delivery and the mock's receive


def test_F03_control_loop_stall(tmp_path: Path, model_paths, caplog) -> None:
    for attempt in range(2):
        f = fly(tmp_path / f"flight{attempt}", model_paths["pursuit"], seed=6,
                tweak=with_product_watchdog, faults=Faults(stall_at_s=1.5, stall_for_s=STALL_S))
        stalls = f.events("fault_stall")
        tripped_at_s = f.daemon.watchdog.tripped_at_s
        if stalls and (tripped_at_s is None or tripped_at_s > stalls[0]["t"]):
            break
        # The watchdog tripped before the fault: only a pause of the host (this VM pauses for
        # up to 175 ms now and then) does that to the product's 100 ms limit. Fly again.
        assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "watchdog"
        caplog.clear()
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "watchdog"
    stall = f.events("fault_stall")[0]
    last_kick = stall["t"]  # the stalled tick kicked the watchdog at its start, then blocked
    limit_s = f.daemon.watchdog.limit_s
    assert limit_s == pytest.approx(2 * DT_S)
    during = [sp for sp in f.setpoints if last_kick < sp["t_s"] < last_kick + STALL_S]
    zero = [sp for sp in during if is_zero(sp)]
    assert zero, "no zero setpoint during the stall"
    t_zero = zero[0]["t_s"]
    assert limit_s <= t_zero - last_kick <= limit_s + POLL_AND_DELIVERY_S
    # MAVSDK's own re-send of the stale command: never non-zero past the watchdog limit.
    stale = [sp for sp in during if not is_zero(sp)]
    assert all(sp["t_s"] - last_kick <= limit_s + POLL_AND_DELIVERY_S for sp in stale), stale
    assert all(is_zero(sp) for sp in during if sp["t_s"] >= t_zero)
    hold = [m for m in f.modes_after(last_kick) if m["to"] == "HOLD"]
    assert hold and hold[0]["t_s"] < last_kick + STALL_S  # Hold while the loop was still blocked
    assert not f.offboard_requests_after(last_kick)
    assert_setpoints_safe(f.setpoints)
    assert "watchdog: control loop stale" in caplog.text


def test_F03_control_loop_raises(tmp_path: Path, model_paths, monkeypatch, caplog) -> None:
    """F3's "or raises": the tick raises 1.5 s into the flight and the process stays alive.
    The daemon, not only the watchdog (5 periods here, so it cannot be what saves the test),
    zeroes the velocity within two control periods, ends in Hold and says why."""
    real = ControlLoop.tick
    raised: list[float] = []

    def tick_that_raises(self: ControlLoop, now: float) -> None:
        if (self.phase == "fly" and self.flight_t0_s is not None and not raised
                and now - self.flight_t0_s > 1.5):
            raised.append(time.monotonic())
            raise RuntimeError("injected fault in the control tick")
        real(self, now)

    monkeypatch.setattr(ControlLoop, "tick", tick_that_raises)
    f = fly(tmp_path, model_paths["pursuit"], seed=6)
    assert raised, "the fault was never injected"
    t_raise = raised[0]
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "control_error"
    assert not f.daemon.watchdog.tripped  # the daemon handled it itself
    after = [sp for sp in f.setpoints if sp["t_s"] > t_raise]
    zero = [sp for sp in after if is_zero(sp)]
    assert zero, "no zero setpoint after the exception"
    assert zero[0]["t_s"] - t_raise <= 2 * DT_S
    # MAVSDK's re-send never carries the stale command past the zero: only zeros from then on.
    assert all(is_zero(sp) for sp in after if sp["t_s"] >= zero[0]["t_s"])
    hold = [m for m in f.modes_after(t_raise) if m["to"] == "HOLD"]
    assert hold and hold[0]["reason"] == "command" and hold[0]["t_s"] - t_raise < 1.0
    assert f.final_mode == "HOLD" and not f.offboard_requests_after(t_raise)
    assert_setpoints_safe(f.setpoints)
    assert "control tick raised RuntimeError('injected fault in the control tick')" in caplog.text
    assert "flight ended by failsafe: control_error" in caplog.text
