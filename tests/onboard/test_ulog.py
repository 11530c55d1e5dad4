"""``flight.ulg``: written at close beside the JSON log, read back with pyulog (topics, fields,
timestamps on the JSON log's clock, values equal to the JSON log's)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyulog  # a base dependency: its reader is the judge of our writer

from onboard import flightlog, ulog

from .test_flightlog import _fly_synthetic  # skips without onnx (the pursuit model needs it)


def _same(a: float, b: float | None) -> bool:
    return (b is None and math.isnan(a)) or (b is not None and a == b)


def _read(log_dir: Path) -> tuple[object, list[dict], list[dict]]:
    u = pyulog.ULog(str(log_dir / ulog.ULOG_NAME))
    _header, records = flightlog.read_log(log_dir)
    return u, records, [r for r in records if r["kind"] == "tick"]


def test_ulog_topics_fields_and_info(tmp_path: Path) -> None:
    log_dir = _fly_synthetic(tmp_path)
    u, _, ticks = _read(log_dir)
    names = {(d.name, d.multi_id) for d in u.data_list}
    for topic in ("kfrl_vehicle", "kfrl_setpoint", "kfrl_observation", "kfrl_action",
                  "kfrl_latency", "kfrl_mode"):
        assert (topic, 0) in names, topic
    for gate in (0, 1):
        assert ("kfrl_estimate", gate) in names and ("kfrl_detection", gate) in names
    sp = u.get_dataset("kfrl_setpoint")
    assert {"timestamp", "vx_m_s", "vy_m_s", "vz_m_s", "hold", "sent"} <= set(sp.data)
    assert len(sp.data["timestamp"]) == len(ticks) == 120
    assert "obs[0]" in u.get_dataset("kfrl_observation").data
    assert "time_base" in u.msg_info_dict and "CLOCK_MONOTONIC" in u.msg_info_dict["time_base"]
    assert isinstance(u.msg_info_dict["kfrl_clock_unix_s"], float)
    assert any(m.message.startswith("begin_flight") for m in u.logged_messages)
    assert not u.file_corruption


def test_ulog_timestamps_and_values_equal_the_json_log(tmp_path: Path) -> None:
    log_dir = _fly_synthetic(tmp_path)
    u, _, ticks = _read(log_dir)
    t_us = np.array([round(r["t"] * 1e6) for r in ticks], dtype=np.uint64)
    assert u.start_timestamp == t_us[0]
    veh = u.get_dataset("kfrl_vehicle").data
    assert np.array_equal(veh["timestamp"], t_us)
    assert np.all(np.diff(veh["timestamp"].astype(np.int64)) > 0)
    sp = u.get_dataset("kfrl_setpoint").data
    for i, r in enumerate(ticks):
        assert [veh[k][i] for k in ("x_m", "y_m", "z_m")] == r["pos"]
        assert [veh[k][i] for k in ("vx_m_s", "vy_m_s", "vz_m_s")] == r["vel"]
        assert all(_same(sp[k][i], r["sp"][j]) for j, k in enumerate(("vx_m_s", "vy_m_s", "vz_m_s")))
        assert bool(sp["hold"][i]) == r["hold"]
    lat = u.get_dataset("kfrl_latency").data
    key = next(iter(ticks[-1]["lat"]))
    assert all(_same(lat[f"{key}_us"][i], r["lat"].get(key)) for i, r in enumerate(ticks))
    # Detections: one row per logged measurement of gate 1, capture time in us on the same clock.
    det = u.get_dataset("kfrl_detection", 1).data
    meas = [(r["t"], m) for r in ticks for m in r["meas"] if m[0] == 1]
    assert len(det["timestamp"]) == len(meas) > 0
    assert [int(x) for x in det["capture_timestamp"]] == [round(m[1] * 1e6) for _, m in meas]
    assert list(det["range_m"]) == [m[3] for _, m in meas]
    est = u.get_dataset("kfrl_estimate", 0).data
    assert all(_same(est["y_m"][i], (r["est"][0] or [None] * 3)[1]) for i, r in enumerate(ticks))


def test_no_ulog_when_the_json_log_failed(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    fl = flightlog.FlightLog(blocker / "log", {"course_file": None})
    fl.close({"ticks": 0})
    assert fl.failed and not (blocker / "log" / ulog.ULOG_NAME).exists()
