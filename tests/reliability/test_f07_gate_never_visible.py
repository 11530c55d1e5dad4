"""F7: the gate is never visible: never arms, never enters offboard, exits non-zero after
``timeouts.track_wait_s``, which it really waited (an immediate exit would not be a wait)."""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import fly

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

WAIT_SLACK_S = 0.3  # the abort is the bound's own timeout: it fires at the bound, not later


def test_F07_gate_never_visible(tmp_path: Path, model_paths, caplog) -> None:
    caplog.set_level(logging.INFO, logger="onboard.daemon")
    wait_s = 2.0
    f = fly(tmp_path, model_paths["pursuit"], seed=1, camera="off",
            tweak=lambda c: replace(c, timeouts=replace(c.timeouts, track_wait_s=wait_s)))
    assert f.code == daemon.EXIT_NO_TRACK
    assert "no track of gate 1" in f.daemon.exit_reason and "not arming" in f.daemon.exit_reason
    # The wait starts once the parameters are checked and ends with the abort: both are log
    # records of the daemon, stamped by logging on one clock.
    started = [r for r in caplog.records if r.getMessage() == "parameters ok"]
    aborted = [r for r in caplog.records if r.getMessage().startswith("flight aborted: no track")]
    assert started and aborted
    waited_s = aborted[0].created - started[0].created
    assert wait_s <= waited_s <= wait_s + WAIT_SLACK_S, f"waited {waited_s:.3f} s"
    assert not f.truth["final"]["armed"]
    assert not [m for m in f.truth["mode_changes"] if m["reason"] == "command"]
    assert not f.setpoints  # not even the offboard priming setpoint
    assert f.daemon.counters.frames == 0
    assert f"no track of gate 1 within {wait_s} s" in caplog.text
