"""F19: the flight log cannot be written (disk full: the log file is /dev/full): the flight
continues, logging degrades with one warning, control timing unchanged."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest

from onboard import daemon, flightlog
from onboard.contract import DT_S

from ._flight import assert_setpoints_safe, fly

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")


def _warnings(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "onboard.flightlog"
            and r.levelno == logging.WARNING]


@needs_dev_full
def test_F19_log_disk_full(tmp_path: Path, model_paths, caplog) -> None:
    log_dir = tmp_path / "log"
    log_dir.mkdir()
    (log_dir / flightlog.LOG_NAME).symlink_to("/dev/full")  # every flush: ENOSPC
    f = fly(tmp_path, model_paths["pursuit"], seed=3, log_dir=log_dir)
    assert f.code == daemon.EXIT_OK and f.daemon.exit_reason == "done"
    assert len(f.daemon.gates_passed) == 2
    assert f.daemon.flightlog is not None and f.daemon.flightlog.failed
    warns = _warnings(caplog)
    assert len(warns) == 1 and "disabled, the flight continues" in warns[0].getMessage()
    c = f.daemon.counters
    iv = np.asarray(c.interval_ms)
    assert len(iv) > 40
    # Timing unchanged: a log that stalled the loop would stretch most intervals. A few long
    # ones are the host's (this VM pauses for up to 175 ms now and then: 3-4 missed deadlines).
    assert abs(np.median(iv) - DT_S * 1e3) < 1.0
    assert (iv > 1.5 * DT_S * 1e3).sum() <= 3 and c.deadline_misses <= 10
    assert not (log_dir / flightlog.SUMMARY_NAME).exists()
    assert_setpoints_safe(f.setpoints)


@needs_dev_full
def test_F19_log_dir_unusable(caplog) -> None:
    """A log directory that cannot be created (under /dev/full): no exception, one warning,
    every later write a no-op."""
    fl = flightlog.FlightLog(Path("/dev/full/kfrl-log"), {"course": "x"})
    for k in range(50):
        fl.write({"kind": "tick", "t": float(k)})
    fl.event(1.0, "finish", outcome="done")
    fl.close({"exit_code": 0})
    assert fl.failed and fl.records == 0
    assert len(_warnings(caplog)) == 1
