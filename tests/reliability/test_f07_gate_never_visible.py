"""F7: the gate is never visible: never arms, never enters offboard, exits non-zero after
``timeouts.track_wait_s``."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import fly

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def test_F07_gate_never_visible(tmp_path: Path, model_paths, caplog) -> None:
    wait_s = 2.0
    f = fly(tmp_path, model_paths["pursuit"], seed=1, camera="off",
            tweak=lambda c: replace(c, timeouts=replace(c.timeouts, track_wait_s=wait_s)))
    assert f.code == daemon.EXIT_NO_TRACK
    assert "no track of gate 1" in f.daemon.exit_reason and "not arming" in f.daemon.exit_reason
    assert not f.truth["final"]["armed"]
    assert not [m for m in f.truth["mode_changes"] if m["reason"] == "command"]
    assert not f.setpoints  # not even the offboard priming setpoint
    assert f.daemon.counters.frames == 0
    assert f"no track of gate 1 within {wait_s} s" in caplog.text
