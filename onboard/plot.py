"""``kfrl-onboard plot LOG``: a flight log as a figure.

With matplotlib (the ``plot`` extra, ``pip install 'kfrl[plot]'``): four panels with axes in
metres, seconds, m/s and microseconds: the top view and the side view (each gate: a swinging
gate's swing path, the course's envelope for its pivot, rod and amplitude, or a static gate's
opening, and an arrow along its normal, the way it is flown through; the detected gate centres
and the tracker's estimates; the vehicle's track, with its yaw as short arrows in the top view;
the pass points, where the track crosses each gate's plane along its normal), commanded vs
measured velocity over time, and the control tick's latency over time. Logs from before the
header carried the gates' poses (``gates``) are drawn as v1 courses (every gate facing north).

Without matplotlib: the OpenCV PNG of before (no axes or legend), with a message that says so.
matplotlib is imported inside the functions: the daemon never loads it
(``tests/test_architecture.py`` checks that no onboard module pulls it in at import).
"""

from __future__ import annotations

import itertools
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from onboard.contract_v2 import CONTRACT_VERSION as CONTRACT_VERSION_V2
from onboard.flightlog import read_log

PNG_NAME = "flight.png"
NO_MATPLOTLIB = ("matplotlib is not installed (pip install 'kfrl[plot]'): drew the OpenCV PNG, "
                 "which has no axes, scale or legend")


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def _arr(rows: list[Any], width: int) -> np.ndarray:
    if not rows:
        return np.zeros((0, width))
    return np.array([[_num(v) for v in (r if r is not None else [None] * width)] for r in rows])


def plot(directory: Path | str, out: Path | str | None = None) -> Path:
    """matplotlib when installed, else the OpenCV PNG (and a message on stderr); the PNG's path."""
    out_path = Path(out) if out is not None else Path(directory) / PNG_NAME
    try:
        fig = figure(directory)
    except ImportError:
        print(NO_MATPLOTLIB, file=sys.stderr)
        return plot_opencv(directory, out_path)
    fig.savefig(out_path, dpi=100)
    return out_path


def pass_points(pos: np.ndarray, gate_x_m: list[float],
                gates: list[dict[str, Any]] | None = None) -> list[tuple[int, np.ndarray]]:
    """(gate, position) where the track first crosses each gate's plane forwards along its
    normal (``gates``: the log header's poses), within three openings of its nominal centre,
    linearly interpolated; without ``gates``, each gate's x (v1: every gate faces north)."""
    if gates is None:
        gates = [{"centre_m": [gx, 0.0, 0.0], "normal": [1.0, 0.0, 0.0], "opening_m": math.inf}
                 for gx in gate_x_m]
    found = []
    for gi, g in enumerate(gates):
        c, n = np.array(g["centre_m"], dtype=np.float64), np.array(g["normal"], dtype=np.float64)
        side = (pos - c) @ n
        for a, b in itertools.pairwise(range(len(pos))):
            xa, xb = side[a], side[b]
            if np.isfinite(xa) and np.isfinite(xb) and xa < 0.0 <= xb:
                p = pos[a] + (-xa / (xb - xa)) * (pos[b] - pos[a])
                if np.linalg.norm(p - c) <= 3.0 * g["opening_m"]:
                    found.append((gi, p))
                    break
    return found


def _swing_envelopes(header: dict[str, Any]) -> list[tuple[float, np.ndarray]]:
    """Per gate (x, the outline of where its centre can be): c = pivot + L (0, sin θ, -cos θ)
    over θ in ±(largest amplitude), out along the longest rod and back along the shortest, so
    the gate of any flight on this course swings inside it (a flight's own rod length and
    amplitude are drawn per episode by the world and are not in the log). Empty when the
    course cannot be loaded."""
    from onboard import gateframe
    from onboard.course import CourseError, load_course

    try:
        course = load_course(header.get("course_file"), v2_geometry=True)
    except (OSError, CourseError, ValueError):
        return []
    out = []
    for g in course.gates:
        if not g.swinging:  # a static gate: its opening, across its normal
            y_axis = gateframe.rotation(g.heading_rad, g.tilt_rad)[:, 1]
            half = 0.5 * g.opening_m * np.array([-1.0, 1.0])[:, None]
            out.append((g.pivot_m[0], np.array(g.pivot_m) + half * y_axis))
            continue
        arc = np.linspace(-g.amplitude_rad[1], g.amplitude_rad[1], 41)
        th = np.concatenate([arc, arc[::-1], arc[:1]])
        rod_m = np.concatenate([np.full(41, g.rod_length_m[1]), np.full(41, g.rod_length_m[0]),
                                [g.rod_length_m[1]]])
        c = gateframe.swing_centre_m(np.array(g.pivot_m), g.heading_rad, g.tilt_rad, rod_m, th)
        out.append((g.pivot_m[0], c))
    return out


def _headings_and_yaw(top: Any, side: Any, header: dict[str, Any],
                      ticks: list[dict[str, Any]], pos: np.ndarray) -> None:
    """Each gate's normal as an arrow at its nominal centre (both views), and the vehicle's
    yaw along its track (top view, every 0.5 s)."""
    gates = header.get("gates") or []
    if gates:
        c = np.array([g["centre_m"] for g in gates], dtype=np.float64)
        n = np.array([g["normal"] for g in gates], dtype=np.float64)
        for ax, axis, sign in ((top, 1, 1.0), (side, 2, -1.0)):
            ax.quiver(c[:, 0], sign * c[:, axis], n[:, 0], sign * n[:, axis], color="darkgreen",
                      angles="xy", scale_units="xy", scale=0.8, width=0.004,
                      label="gate heading (normal)")
    if not ticks:
        return
    yaw = np.array([_num(r.get("yaw")) for r in ticks])  # logs from before yaw: None, dropped
    keep = np.arange(0, len(ticks), 10)  # every 10th tick: 0.5 s at 20 Hz
    keep = keep[np.isfinite(yaw[keep]) & np.all(np.isfinite(pos[keep]), axis=1)]
    if len(keep):
        top.quiver(pos[keep, 0], pos[keep, 1], np.cos(yaw[keep]), np.sin(yaw[keep]),
                   color="tab:purple", angles="xy", scale_units="xy", scale=2.0, width=0.003,
                   label="vehicle yaw")


def title(header: dict[str, Any], directory: Path | str) -> str:
    """The figure's title. A v1 model flies its own scenario, so that names the flight; a v2
    model's scenario is what it was trained on (e.g. random courses), so the title names the
    course it flew (from the header's contract metadata) and the training scenario beside it."""
    contract = header.get("contract") or {}
    scenario = header.get("scenario", "")
    if header.get("contract_version") == CONTRACT_VERSION_V2 and contract.get("kfrl.course"):
        return (f"kfrl: course {contract['kfrl.course']} (contract v2, trained on {scenario}), "
                f"log {Path(directory).name}")
    return f"kfrl: {scenario}, log {Path(directory).name}"


def figure(directory: Path | str) -> Any:
    """The matplotlib ``Figure`` (no pyplot, so no global state or GUI backend)."""
    from matplotlib.figure import Figure

    header, records = read_log(directory)
    ticks = [r for r in records if r.get("kind") == "tick"]
    fig = Figure(figsize=(12, 10), layout="constrained")
    fig.suptitle(title(header, directory))
    top, side, vel, lat = fig.subplots(4, 1, height_ratios=(1.2, 1.0, 1.0, 0.8))
    t0 = ticks[0]["t"] if ticks else 0.0
    t = np.array([r["t"] - t0 for r in ticks])
    pos = _arr([r["pos"] for r in ticks], 3)
    _views(top, side, header, ticks, pos)
    _velocity(vel, ticks, t)
    lat_us = np.array([_num((r.get("lat") or {}).get("tick")) for r in ticks])
    lat.plot(t, lat_us, lw=0.8, color="tab:gray", label="tick (pipeline + send)")
    lat.set(xlabel="time since first tick [s]", ylabel="latency [µs]", title="control tick latency")
    lat.legend(loc="upper right")
    lat.grid(alpha=0.3)
    return fig


def _views(top: Any, side: Any, header: dict[str, Any], ticks: list[dict[str, Any]],
           pos: np.ndarray) -> None:
    """Top view (x north, y east) and side view (x north, altitude = -z)."""
    views = ((top, 1, 1.0, "y east [m]", "top view"), (side, 2, -1.0, "altitude (-z) [m]", "side view"))
    for ax, axis, sign, ylabel, title in views:
        for gi, (gx, c) in enumerate(_swing_envelopes(header)):
            ax.plot(c[:, 0], sign * c[:, axis], color="tab:green", lw=3, alpha=0.5,
                    label="swing range (course)" if gi == 0 else None)
            ax.annotate(f"gate {gi}", (gx, sign * c[:, axis].max()), textcoords="offset points",
                        xytext=(4, 4), color="tab:green")
        for gi in sorted({int(m[0]) for r in ticks for m in r.get("meas") or []}):
            z = np.array([[_num(v) for v in m[2]] for r in ticks for m in r.get("meas") or []
                          if int(m[0]) == gi])
            ax.scatter(z[:, 0], sign * z[:, axis], s=4, color="tab:olive",
                       label="detected gate centres" if gi == 0 else None)
        est = [row for r in ticks for row in r.get("est") or [] if row is not None]
        e = _arr(est, 3)
        if len(e):
            ax.scatter(e[:, 0], sign * e[:, axis], s=2, color="tab:orange", alpha=0.4,
                       label="tracker estimates")
        ax.plot(pos[:, 0], sign * pos[:, axis], color="tab:blue", lw=1.5, label="vehicle")
        for k, (_gi, p) in enumerate(pass_points(pos, header.get("gate_x_m", []),
                                                 header.get("gates"))):
            ax.plot(p[0], sign * p[axis], "rx", ms=10, mew=2, label="pass point" if k == 0 else None)
            ax.annotate(f"{sign * p[axis]:+.2f} m", (p[0], sign * p[axis]),
                        textcoords="offset points", xytext=(6, -12), color="red")
        ax.set(xlabel="x north [m]", ylabel=ylabel, title=title)
        ax.grid(alpha=0.3)
    _headings_and_yaw(top, side, header, ticks, pos)
    for ax in (top, side):
        ax.legend(loc="upper left", fontsize="small")
    top.set_aspect("equal", adjustable="datalim")


def _velocity(ax: Any, ticks: list[dict[str, Any]], t: np.ndarray) -> None:
    sp = _arr([r["sp"] for r in ticks], 3)
    v = _arr([r["vel"] for r in ticks], 3)
    for i, (name, colour) in enumerate((("north", "tab:blue"), ("east", "tab:red"),
                                        ("down", "tab:green"))):
        ax.plot(t, sp[:, i], "--", color=colour, lw=1, label=f"commanded {name}")
        ax.plot(t, v[:, i], "-", color=colour, lw=1.2, label=f"measured {name}")
    ax.set(xlabel="time since first tick [s]", ylabel="velocity [m/s]",
           title="commanded (setpoint) vs measured velocity, NED")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", ncol=3, fontsize="small")


def plot_opencv(directory: Path | str, out: Path | str | None = None) -> Path:
    """Trajectory (top and side view) with the gates, and commands over time, as PNG (OpenCV)."""
    import cv2  # onboard dependency; matplotlib is not

    header, records = read_log(directory)
    ticks = [r for r in records if r.get("kind") == "tick"]
    w, h = 1200, 900
    img = np.full((h, w, 3), 255, np.uint8)
    x_lo, x_hi = -4.0, 20.0
    pos = np.array([[_num(v) for v in r["pos"]] for r in ticks]) if ticks else np.zeros((0, 3))

    def px(x: float, y: float, top: int, y_lo: float, y_hi: float, ph: int) -> tuple[int, int]:
        u = int(40 + (x - x_lo) / (x_hi - x_lo) * (w - 80))
        v = int(top + (y - y_lo) / (y_hi - y_lo) * ph)
        return u, v

    panels = [("top view: x north (right), y east (down)", 1, 20, -6.0, 6.0, 260),
              ("side view: x north, z down (up is up)", 2, 320, -6.0, 0.5, 260)]
    for title, axis, top, lo, hi, ph in panels:
        cv2.putText(img, title, (40, top + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        cv2.rectangle(img, px(x_lo, lo, top, lo, hi, ph), px(x_hi, hi, top, lo, hi, ph),
                      (180, 180, 180))
        for gx in header.get("gate_x_m", []):
            cv2.line(img, px(gx, lo, top, lo, hi, ph), px(gx, hi, top, lo, hi, ph), (0, 160, 0), 1)
        pts = [px(p[0], p[axis], top, lo, hi, ph) for p in pos if np.all(np.isfinite(p))]
        for a, b in itertools.pairwise(pts):
            cv2.line(img, a, b, (200, 60, 0), 2)
        for r in ticks:
            for row in r.get("est") or []:
                e = [_num(v) for v in row]
                if all(math.isfinite(v) for v in e):
                    cv2.circle(img, px(e[0], e[axis], top, lo, hi, ph), 1, (0, 140, 255), -1)
    # Commands over time.
    top, ph = 620, 250
    if ticks:
        t0 = ticks[0]["t"]
        t_end = max(ticks[-1]["t"] - t0, 1e-3)
        cv2.putText(img, "setpoint N (blue) E (red) D (green), m/s, -5..5", (40, top - 8),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        for i, colour in enumerate(((200, 0, 0), (0, 0, 200), (0, 150, 0))):
            pts = [(int(40 + (r["t"] - t0) / t_end * (w - 80)),
                    int(top + ph / 2 - _num(r["sp"][i]) / 5.0 * ph / 2)) for r in ticks]
            for a, b in itertools.pairwise(pts):
                cv2.line(img, a, b, colour, 1)
    out_path = Path(out) if out is not None else Path(directory) / PNG_NAME
    if not cv2.imwrite(str(out_path), img):
        raise OSError(f"{out_path}: could not write PNG")
    return out_path
