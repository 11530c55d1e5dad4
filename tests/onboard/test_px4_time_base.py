"""The flight log's tie to PX4's boot time, learned from ODOMETRY in a real daemon flight against
the mock (whose stamps are its boot time, like PX4's: ``t0_monotonic_s`` in its ready file is
that boot on the shared CLOCK_MONOTONIC)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pyulog
import pytest

from onboard import daemon, flightlog, ulog

from ._daemon_support import config_for, running_mock
from .test_daemon_flight import BUNDLED

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def test_flight_log_carries_the_offset_to_the_autopilots_boot_time(tmp_path: Path) -> None:
    with running_mock(tmp_path / "mock", seed=11, camera="detections") as mock:
        cfg = config_for(mock, BUNDLED, tmp_path, "udp-detections")
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        boot_s = mock.ready["t0_monotonic_s"]
        uptime_s = time.monotonic() - boot_s  # the mock still runs: its uptime at the log's end
    assert code == daemon.EXIT_OK, d.exit_reason
    summary = json.loads((tmp_path / "log" / flightlog.SUMMARY_NAME).read_text())
    offset_s, n = summary["px4_boot_offset_s"], summary["px4_boot_offset_samples"]
    assert n > 100  # ODOMETRY at 30 Hz over a flight of several seconds
    # Receipt minus stamp is the boot time plus the least transport delay (a local socket).
    assert 0.0 <= offset_s - boot_s < 0.02, (offset_s, boot_s)
    print(f"offset - mock boot = {(offset_s - boot_s) * 1e3:.3f} ms over {n} samples")
    u = pyulog.ULog(str(tmp_path / "log" / ulog.ULOG_NAME))
    info = u.msg_info_dict
    assert info["kfrl_px4_boot_offset_s"] == offset_s
    assert info["kfrl_px4_boot_offset_samples"] == n
    assert "PX4 boot time = timestamp - kfrl_px4_boot_offset_s" in info["time_base"]
    # On PX4's time base the flight falls after the mock's boot and within its uptime.
    stamps_us = u.get_dataset("kfrl_vehicle").data["timestamp"].astype(np.int64)
    px4_us = stamps_us - round(offset_s * 1e6)
    assert px4_us[0] > 0 and px4_us[-1] < uptime_s * 1e6


def test_without_odometry_the_ulog_says_the_offset_is_unknown(tmp_path: Path) -> None:
    path = ulog.write({"format": flightlog.FORMAT}, [{"kind": "event", "t": 1.0, "event": "x"}],
                      tmp_path / "f.ulg", {"px4_boot_offset_s": None, "px4_boot_offset_samples": 0})
    info = pyulog.ULog(str(path)).msg_info_dict
    assert "not known" in info["time_base"] and "kfrl_px4_boot_offset_s" not in info
