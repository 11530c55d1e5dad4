"""Flight log: newline-delimited JSON per tick, ``summary.json`` at the end, offline replay, plot.

Layout of a log directory::

    LOG/flight.jsonl   one JSON object per line: a "header" first, then "tick" and "event" lines
    LOG/summary.json   written at the end (gates passed, counts, latency percentiles)
    LOG/flight.ulg     written at the end from flight.jsonl (``onboard.ulog``), for PX4's tools
    LOG/flight.png     ``kfrl-onboard plot LOG`` (``onboard.plot``)

Why newline JSON: a crash loses at most the unflushed tail (flushed every ``flush_every``
records, ~1 s at 20 Hz), a partial last line is skipped by the reader, and Python's float repr
round-trips exactly, which is what lets ``replay`` reproduce setpoints bit for bit. A tick line
is ~1 kB: ~70 MB per hour at 20 Hz.

Disk full (F19): any ``OSError`` while writing logs one warning and turns the logger into a
no-op; the flight goes on and control timing is unchanged (writes are small and buffered).

A tick line holds the pipeline's inputs (``t``, ``pos``, ``vel``, ``yaw`` the vehicle's yaw in
rad, ``meas``: gate, capture time, world position, range) and its outputs (``sp`` setpoint,
``yaw_sp`` the yaw setpoint in degrees, 0 for contract v1, ``hold``, ``reason``, ``obs``, ``act``,
``target``, ``coast``, ``est``, ``codes``, and for contract v2 ``xing``, the target plane's
forward crossings as [gate, outcome, miss m]), plus the phase, the vehicle mode and the per-stage
latencies in microseconds (``lat``). The header carries the course from above (``gates``: each
gate's nominal centre, heading and normal) and, for v2, the yaw rate limit; a ``yaw_rate`` event
records the limit read from the vehicle (its ``MPC_YAWRAUTO_MAX``).
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

log = logging.getLogger(__name__)

LOG_NAME = "flight.jsonl"
SUMMARY_NAME = "summary.json"
FORMAT = "kfrl-flightlog/1"


def _clean(v: Any) -> Any:
    """JSON has no NaN/inf; ours are written as null and read back as NaN where numbers go."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_clean(x) for x in v]
    if isinstance(v, np.floating):
        return _clean(float(v))
    if isinstance(v, np.integer):
        return int(v)
    return v


class FlightLog:
    def __init__(self, directory: Path, header: dict[str, Any], flush_every: int = 20) -> None:
        self.dir = Path(directory)
        self.flush_every = flush_every
        self._pending = 0
        self._f: TextIO | None = None
        self.failed = False
        self.records = 0
        self.flushes = 0
        self.flush_max_ms = 0.0  # the longest flush: the one write syscall on the loop thread
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            self._f = (self.dir / LOG_NAME).open("w", encoding="utf-8", buffering=64 * 1024)
        except OSError as e:
            self._fail(e)
        # Read together, so a log on the monotonic clock can be placed in UTC (ULog info too).
        clock = {"monotonic_s": time.monotonic(), "unix_s": time.time()}
        self.write({"kind": "header", "format": FORMAT, "clock": clock, **header})

    def _fail(self, e: OSError) -> None:
        if not self.failed:
            log.warning("flight log %s disabled, the flight continues: %s", self.dir, e)
        self.failed = True
        f, self._f = self._f, None
        if f is not None:
            try:
                f.close()
            except OSError:
                pass

    def write(self, record: dict[str, Any]) -> None:
        if self._f is None:
            return
        try:
            self._f.write(json.dumps(_clean(record), separators=(",", ":")) + "\n")
            self.records += 1
            self._pending += 1
            if self._pending >= self.flush_every:
                self._timed_flush()
        except OSError as e:
            self._fail(e)

    def _timed_flush(self) -> None:
        assert self._f is not None
        t0 = time.perf_counter_ns()
        self._f.flush()
        ms = (time.perf_counter_ns() - t0) / 1e6
        self.flushes += 1
        if ms > self.flush_max_ms:
            self.flush_max_ms = ms
        self._pending = 0

    def event(self, t_s: float, name: str, **detail: Any) -> None:
        self.write({"kind": "event", "t": t_s, "event": name, **detail})

    def flush(self) -> None:
        if self._f is None:
            return
        try:
            self._timed_flush()
        except OSError as e:
            self._fail(e)

    def close(self, summary: dict[str, Any] | None = None) -> None:
        self.flush()
        if self._f is not None:
            try:
                self._f.close()
            except OSError as e:
                self._fail(e)
            self._f = None
        if summary is not None and not self.failed:
            try:
                (self.dir / SUMMARY_NAME).write_text(json.dumps(_clean(summary), indent=2) + "\n")
            except OSError as e:
                self._fail(e)
        if not self.failed:
            self._ulog(summary)

    def _ulog(self, summary: dict[str, Any] | None) -> None:
        """``flight.ulg`` from the closed JSON log: after the loop, so no tick waits on it."""
        import struct

        from onboard import ulog

        try:
            header, records = read_log(self.dir)
            ulog.write(header, records, self.dir / ulog.ULOG_NAME, summary)
        except (OSError, ValueError, KeyError, TypeError, struct.error) as e:
            # A record the writer cannot encode costs the ULog, never the flight's exit code.
            log.warning("flight log %s: no ULog written: %s", self.dir, e)


def read_log(directory: Path | str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(header, records after it); a torn last line is skipped."""
    p = Path(directory)
    path = p / LOG_NAME if p.is_dir() else p
    header: dict[str, Any] | None = None
    records: list[dict[str, Any]] = []
    with path.open(encoding="utf-8") as f:
        for line in f:
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("kind") == "header":
                header = rec
            else:
                records.append(rec)
    if header is None:
        raise ValueError(f"{path}: no header line (not a kfrl flight log?)")
    if header.get("format") != FORMAT:
        raise ValueError(f"{path}: format {header.get('format')!r}, expected {FORMAT!r}")
    return header, records


def percentiles(values: list[float], qs: tuple[float, ...] = (50.0, 99.0)) -> dict[str, float]:
    if not values:
        return {f"p{int(q)}": math.nan for q in qs}
    a = np.asarray(values, dtype=np.float64)
    return {f"p{int(q)}": float(np.percentile(a, q)) for q in qs}


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def tick_record(t_s: float, phase: str, mode: str | None, pos: Any, vel: Any, meas: list[Any],
                out: Any, sent: bool, tick_us: float | None = None,
                yaw_rad: float = 0.0) -> dict[str, Any]:
    """One "tick" line: the pipeline's inputs (``t``, ``pos``, ``vel``, ``yaw``, ``meas``) and
    outputs."""
    lat = dict(out.latency_us)
    if tick_us is not None:
        lat["tick"] = tick_us
    rec = {
        "kind": "tick", "t": t_s, "phase": phase, "mode": mode,
        "pos": [float(x) for x in pos], "vel": [float(x) for x in vel], "yaw": float(yaw_rad),
        "meas": [m.as_list() for m in meas], "sp": list(out.velocity_m_s),
        "yaw_sp": out.yaw_deg, "sent": sent,
        "hold": out.hold, "reason": out.reason, "coast": out.coasting, "target": out.target,
        "obs": out.obs, "act": out.action, "age": out.detection_age_s, "codes": out.codes,
        "est": out.gate_est_m, "lat": lat,
    }
    if out.crossings:
        rec["xing"] = out.crossings
    return rec


def gates_from_above(course: Any) -> list[dict[str, Any]]:
    """Each gate's nominal pose for the log (what the plot draws from above): its nominal
    centre, heading, tilt, unit normal, opening, and pivot (swinging gates)."""
    from onboard import gateframe

    out = []
    for k, g in enumerate(course.gates):
        n = gateframe.normal(g.heading_rad, g.tilt_rad).tolist()
        out.append({"index": k, "centre_m": list(course.nominal_centre_m(k)),
                    "heading_deg": g.heading_deg, "tilt_deg": g.tilt_deg, "normal": n,
                    "opening_m": g.opening_m, "swinging": g.swinging,
                    "pivot_m": list(g.pivot_m) if g.swinging else None})
    return out


def header_for(course_source: str | None, model_path: str, model_sha256: str, scenario: str,
               safety_cfg: Any, tracker_cfg: Any, v_max_m_s: float, gate_x_m: list[float],
               extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """What ``replay`` needs to rebuild the exact pipeline that flew."""
    from dataclasses import asdict

    return {
        "course_file": course_source,
        "model_path": model_path,
        "model_sha256": model_sha256,
        "scenario": scenario,
        "safety": asdict(safety_cfg),
        "tracker": asdict(tracker_cfg),
        "v_max_m_s": v_max_m_s,
        "gate_x_m": gate_x_m,
        **(extra or {}),
    }


def replay(directory: Path | str, model_path: Path | str | None = None) -> dict[str, Any]:
    """Re-run the pipeline on the logged inputs; count setpoints that differ from the log.

    Exactness is the point: every logged setpoint must come out bit-identical."""
    from onboard.course import load_course
    from onboard.estimation import PendulumEKFConfig, TrackerConfig
    from onboard.params import VelocityLimits
    from onboard.pipeline import Measurement, Pipeline
    from onboard.policy import OnnxPolicy
    from onboard.safety import Safety, SafetyConfig

    header, records = read_log(directory)
    policy = OnnxPolicy(model_path or header["model_path"])
    if policy.sha256 != header["model_sha256"]:
        raise ValueError(
            f"model sha256 {policy.sha256} differs from the logged {header['model_sha256']}"
        )
    course = load_course(header["course_file"], v2_geometry=policy.v2)
    s = dict(header["safety"])
    s["limits"] = VelocityLimits(**s["limits"])
    s["world_min_m"] = tuple(s["world_min_m"])
    s["world_max_m"] = tuple(s["world_max_m"])
    ekf = header.get("ekf")
    args = (Safety(SafetyConfig(**s)), TrackerConfig(**header["tracker"]), header["v_max_m_s"],
            header.get("fly_through_s", 0.0))
    kw = {"tracker_kind": header.get("tracker_kind", "cv"),
          "ekf_cfg": None if ekf is None else PendulumEKFConfig(**ekf)}
    if policy.v2:
        from onboard.pipeline_v2 import PipelineV2

        pipe: Pipeline = PipelineV2(course, policy, *args, **kw,
                                    yaw_rate_max_rad_s=header["yaw_rate_max_rad_s"])
    else:
        pipe = Pipeline(course, policy.scenario, policy, *args, **kw)
    n = mismatches = 0
    first_bad: int | None = None
    for r in records:
        if r.get("kind") == "event" and r.get("event") == "begin_flight":
            pipe.begin_flight()
        if r.get("kind") == "event" and r.get("event") == "yaw_rate" and policy.v2:
            pipe.yaw_rate_max_rad_s = r["yaw_rate_max_rad_s"]  # type: ignore[attr-defined]
        if r.get("kind") != "tick":
            continue
        meas = [Measurement.from_list(m) for m in r["meas"]]
        out = pipe.tick(r["t"], np.array([_num(v) for v in r["pos"]]),
                        np.array([_num(v) for v in r["vel"]]), meas,
                        drone_yaw_rad=_num(r.get("yaw", 0.0)))
        n += 1
        if (list(out.velocity_m_s) != [_num(v) for v in r["sp"]] or out.hold != r["hold"]
                or out.yaw_deg != _num(r.get("yaw_sp", 0.0))):
            mismatches += 1
            if first_bad is None:
                first_bad = n - 1
    return {"ticks": n, "mismatches": mismatches, "first_mismatch": first_bad}
