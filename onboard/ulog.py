"""The flight as ULog (``LOG/flight.ulg``), for Flight Review, PlotJuggler, Foxglove and pyulog.

Written at close from the JSON-lines log (``flightlog.FlightLog.close``), so the control loop
never waits on it and every value is the JSON log's value (doubles: JSON floats round-trip, so
nothing is rounded to float32; null is NaN).

Why our own writer: pyulog 1.3's ``ULog.write_ulog`` serialises a ``ULog`` object that was
parsed from a file; building one from scratch means filling its private fields
(``_message_formats``, ``_data_list`` of ``_MessageAddLogged``...). The format is small
(PX4 "ULog File Format": header, flag bits, F/I/A/D/L messages), so it is written here with
``struct`` and read back with pyulog's reader in the tests.

Format facts that matter:

- Every message is ``uint16 size, uint8 type, payload``; the 16-byte file header is the magic
  ``ULog\\x01\\x12\\x35``, version 1, and the start timestamp (uint64, microseconds).
- The flag-bits message (``B``) must come right after the header; readers check it.
- ``uint64_t timestamp`` is the first field of every format, as in PX4's own topics; readers
  (pyulog, PlotJuggler) find it by name.
- A topic with several instances (one per gate) is one format subscribed several times with
  ``multi_id`` = gate index.

Time base: ``timestamp`` is the daemon's clock (``time.monotonic``, CLOCK_MONOTONIC) in
microseconds, the same clock as the JSON log's ``t``. PX4's own ``.ulg`` is on PX4's boot time;
the daemon learns the offset between the two from ODOMETRY's ``time_usec`` (``TelemetryCache``:
the minimum of receipt time minus stamp), and the summary passed at close carries it. The info
messages give it as ``kfrl_px4_boot_offset_s`` (double, seconds) with ``kfrl_px4_boot_offset_samples``,
and ``time_base`` spells the rule out: PX4 time = timestamp - offset. Without ODOMETRY (or
without a summary) ``time_base`` says the offset is unknown. ``kfrl_clock_monotonic_s`` /
``kfrl_clock_unix_s`` (read together when the log opened) tie the clock to UTC as well.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterable
from pathlib import Path
from typing import Any, BinaryIO

ULOG_NAME = "flight.ulg"
MAGIC = b"ULog\x01\x12\x35"
VERSION = 1
TIME_BASE = "daemon CLOCK_MONOTONIC (time.monotonic) in us, the JSON log's t; "
TIME_BASE_KNOWN = (TIME_BASE + "PX4 boot time = timestamp - kfrl_px4_boot_offset_s * 1e6 (the least "
                   "receipt-minus-stamp of kfrl_px4_boot_offset_samples ODOMETRY samples); "
                   "kfrl_clock_* ties it to UTC")
TIME_BASE_UNKNOWN = (TIME_BASE + "offset to PX4 boot time not known (no ODOMETRY received); "
                     "kfrl_clock_* ties it to UTC")

# Topic -> fields after ``uint64_t timestamp``; arrays are sized per flight (see _formats).
_VEC3 = ["double x_m", "double y_m", "double z_m"]
TOPICS: dict[str, list[str]] = {
    "kfrl_vehicle": [*_VEC3, "double vx_m_s", "double vy_m_s", "double vz_m_s"],
    "kfrl_setpoint": ["double vx_m_s", "double vy_m_s", "double vz_m_s", "uint8_t sent",
                      "uint8_t hold", "uint8_t coasting", "int8_t target_gate"],
    "kfrl_estimate": list(_VEC3),
    "kfrl_detection": ["uint64_t capture_timestamp", *_VEC3, "double range_m"],
    "kfrl_mode": ["char[16] phase", "char[32] mode"],
}


def _us(t_s: float) -> int:
    us = round(t_s * 1e6)
    if us < 0:
        raise ValueError(f"time {t_s} s is before the clock's zero: no ULog timestamp for it")
    return int(us)


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


def _msg(kind: bytes, payload: bytes) -> bytes:
    if len(payload) > 0xFFFF:
        raise ValueError(f"ULog message {kind!r} of {len(payload)} bytes does not fit uint16")
    return struct.pack("<HB", len(payload), kind[0]) + payload


def _info(key: str, value: Any) -> bytes:
    """``I`` message; the key carries the type ("char[5] sys_name", "double x")."""
    if isinstance(value, str):
        raw = value.encode()
        typed, data = f"char[{len(raw)}] {key}", raw
    elif isinstance(value, float):
        typed, data = f"double {key}", struct.pack("<d", value)
    else:
        typed, data = f"int32_t {key}", struct.pack("<i", int(value))
    k = typed.encode()
    return _msg(b"I", struct.pack("<B", len(k)) + k + data)


class _Topic:
    """One format: its ``F`` text and a packer for the values after the timestamp."""

    def __init__(self, name: str, fields: list[str]) -> None:
        self.name = name
        self.fields = ["uint64_t timestamp", *fields]
        codes = {"double": "d", "uint64_t": "Q", "uint8_t": "B", "int8_t": "b", "float": "f"}
        fmt = "<Q"
        for f in fields:
            typ = f.split(" ")[0]
            base, _, n = typ.partition("[")
            if base == "char":
                fmt += f"{int(n[:-1])}s"
            else:
                fmt += codes[base] * (int(n[:-1]) if n else 1)
        self.packer = struct.Struct(fmt)

    def format_message(self) -> bytes:
        return _msg(b"F", (self.name + ":" + "".join(f + ";" for f in self.fields)).encode())


class UlogWriter:
    """Definitions first (formats, info), then subscriptions and data, as the spec orders them."""

    def __init__(self, f: BinaryIO, start_us: int, topics: dict[str, list[str]],
                 instances: dict[str, Iterable[int]], info: dict[str, Any]) -> None:
        self.f = f
        self.topics = {n: _Topic(n, fl) for n, fl in topics.items()}
        self.msg_ids: dict[tuple[str, int], int] = {}
        f.write(MAGIC + struct.pack("<BQ", VERSION, start_us))
        f.write(_msg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0)))
        for t in self.topics.values():
            f.write(t.format_message())
        for k, v in info.items():
            f.write(_info(k, v))
        for name in self.topics:
            for multi_id in sorted(set(instances.get(name, (0,)))):
                msg_id = len(self.msg_ids)
                self.msg_ids[(name, multi_id)] = msg_id
                f.write(_msg(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode()))

    def data(self, name: str, t_us: int, values: Iterable[Any], multi_id: int = 0) -> None:
        payload = self.topics[name].packer.pack(t_us, *values)
        self.f.write(_msg(b"D", struct.pack("<H", self.msg_ids[(name, multi_id)]) + payload))

    def text(self, t_us: int, message: str, level: bytes = b"6") -> None:
        """``L`` message (level '6' INFO): the JSON log's events, shown as PX4's log messages."""
        self.f.write(_msg(b"L", struct.pack("<BQ", level[0], t_us) + message.encode()[:60000]))


def _shapes(ticks: list[dict[str, Any]]) -> tuple[dict[str, list[str]], dict[str, set[int]]]:
    """This flight's formats (observation/action sizes, latency keys) and instances (gates)."""
    topics = dict(TOPICS)
    n_obs = max((len(r["obs"]) for r in ticks if r.get("obs")), default=0)
    n_act = max((len(r["act"]) for r in ticks if r.get("act")), default=0)
    if n_obs:
        topics["kfrl_observation"] = [f"double[{n_obs}] obs"]
    if n_act:
        topics["kfrl_action"] = [f"double[{n_act}] action"]
    if any("yaw" in r for r in ticks):  # logs from before the yaw fields have no kfrl_yaw
        topics["kfrl_yaw"] = ["double yaw_rad", "double yaw_setpoint_deg"]
    lat_keys = sorted({k for r in ticks for k in (r.get("lat") or {})})
    if lat_keys:
        topics["kfrl_latency"] = [f"double {k}_us" for k in lat_keys]
    gates_est = {i for r in ticks for i in range(len(r.get("est") or []))}
    gates_meas = {int(m[0]) for r in ticks for m in r.get("meas") or []}
    return topics, {"kfrl_estimate": gates_est or {0}, "kfrl_detection": gates_meas or {0}}


def _tick(w: UlogWriter, r: dict[str, Any], last_mode: list[Any]) -> None:
    t = _us(r["t"])
    w.data("kfrl_vehicle", t, [*map(_f, r["pos"]), *map(_f, r["vel"])])
    target = r.get("target")
    w.data("kfrl_setpoint", t, [*map(_f, r["sp"]), bool(r.get("sent")), bool(r.get("hold")),
                                 bool(r.get("coast")), -1 if target is None else int(target)])
    if "kfrl_yaw" in w.topics:
        w.data("kfrl_yaw", t, [_f(r.get("yaw")), _f(r.get("yaw_sp"))])
    for gi, row in enumerate(r.get("est") or []):
        w.data("kfrl_estimate", t, [_f(v) for v in row], gi)
    for m in r.get("meas") or []:
        w.data("kfrl_detection", t, [_us(m[1]), *map(_f, m[2]), _f(m[3])], int(m[0]))
    mode = [str(r.get("phase") or ""), str(r.get("mode") or "")]
    if mode != last_mode:
        last_mode[:] = mode
        w.data("kfrl_mode", t, [s.encode() for s in mode])
    topics = w.topics
    if r.get("obs") and "kfrl_observation" in topics:
        n = topics["kfrl_observation"].packer.size // 8 - 1
        w.data("kfrl_observation", t, (list(map(_f, r["obs"])) + [math.nan] * n)[:n])
    if r.get("act") and "kfrl_action" in topics:
        n = topics["kfrl_action"].packer.size // 8 - 1
        w.data("kfrl_action", t, (list(map(_f, r["act"])) + [math.nan] * n)[:n])
    if "kfrl_latency" in topics:
        lat = r.get("lat") or {}
        keys = [f.split(" ")[1][:-3] for f in topics["kfrl_latency"].fields[1:]]
        w.data("kfrl_latency", t, [_f(lat.get(k)) for k in keys])


def _time_base(summary: dict[str, Any] | None) -> dict[str, Any]:
    offset_s = (summary or {}).get("px4_boot_offset_s")
    if not isinstance(offset_s, int | float):
        return {"time_base": TIME_BASE_UNKNOWN}
    return {"time_base": TIME_BASE_KNOWN, "kfrl_px4_boot_offset_s": float(offset_s),
            "kfrl_px4_boot_offset_samples": int((summary or {}).get("px4_boot_offset_samples", 0))}


def write(header: dict[str, Any], records: list[dict[str, Any]], path: Path,
          summary: dict[str, Any] | None = None) -> Path:
    """``records`` (``flightlog.read_log``'s) as ULog at ``path``; returns ``path``. ``summary``
    (``summary.json``'s) gives the offset to PX4's boot time when the daemon learned it."""
    ticks = [r for r in records if r.get("kind") == "tick"]
    timed = [r for r in records if isinstance(r.get("t"), int | float)]
    start_us = _us(min(r["t"] for r in timed)) if timed else 0
    topics, instances = _shapes(ticks)
    clock = header.get("clock") or {}
    info: dict[str, Any] = {"sys_name": "kfrl-onboard", **_time_base(summary),
                            "kfrl_format": str(header.get("format", "")),
                            "kfrl_model_sha256": str(header.get("model_sha256", "")),
                            "kfrl_scenario": str(header.get("scenario", ""))}
    for k in ("monotonic_s", "unix_s"):
        if isinstance(clock.get(k), int | float):
            info[f"kfrl_clock_{k}"] = float(clock[k])
    last_mode: list[Any] = []
    with path.open("wb") as f:
        w = UlogWriter(f, start_us, topics, instances, info)
        for r in timed:  # records are in the loop's order: timestamps never go back
            if r.get("kind") == "tick":
                _tick(w, r, last_mode)
            else:
                detail = {k: v for k, v in r.items() if k not in ("kind", "t", "event")}
                w.text(_us(r["t"]), f"{r.get('event')} {json.dumps(detail)}" if detail
                       else str(r.get("event")))
    return path
