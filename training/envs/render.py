"""Top (x-y) and side (x-z) views of one copy of the gate world, drawn with OpenCV (fast)."""

from __future__ import annotations

import cv2
import numpy as np

from training.envs.core import GatesCore

PX_PER_M = 30
MARGIN_PX = 24
_BG = (255, 255, 255)
_BOX = (90, 90, 90)
_GATE = (200, 40, 40)
_TARGET = (230, 120, 0)
_ARC = (240, 170, 170)
_TRAJ = (30, 90, 220)
_START = (20, 160, 20)


class _View:
    """Maps world (a, b) metres to pixels: a (course x) to the right, b downwards."""

    def __init__(self, a_lo: float, b_lo: float, top_px: int) -> None:
        self.a_lo, self.b_lo, self.top_px = a_lo, b_lo, top_px

    def px(self, a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
        u = MARGIN_PX + (np.asarray(a, dtype=np.float64) - self.a_lo) * PX_PER_M
        v = self.top_px + (np.asarray(b, dtype=np.float64) - self.b_lo) * PX_PER_M
        return np.stack([u, v], axis=-1).round().astype(np.int32)


def render_world(core: GatesCore, i: int, trajectory_m: np.ndarray) -> np.ndarray:
    """An RGB uint8 image of copy ``i``: world box, gates (now + swing arc), trajectory, start.
    Top panel: x right, y (east) down. Bottom panel: x right, z (down) down, so "up" is up."""
    course = core.cfg.course
    lo, hi = np.array(course.world.min_m), np.array(course.world.max_m)
    span = hi - lo
    w = int(2 * MARGIN_PX + span[0] * PX_PER_M)
    top_h = int(span[1] * PX_PER_M)
    side_h = int(span[2] * PX_PER_M)
    h = int(3 * MARGIN_PX + top_h + side_h)
    img = np.full((h, w, 3), _BG, dtype=np.uint8)
    views = (
        (_View(lo[0], lo[1], MARGIN_PX), 1, "top view (x-y)"),
        (_View(lo[0], lo[2], 2 * MARGIN_PX + top_h), 2, "side view (x-z)"),
    )
    gm = core.gates
    centres = core.centres_m[i]
    for view, axis, title in views:
        corners = view.px(np.array([lo[0], hi[0]]), np.array([lo[axis], hi[axis]]))
        cv2.rectangle(img, tuple(corners[0]), tuple(corners[1]), _BOX, 1)
        cv2.putText(img, title, (MARGIN_PX, view.top_px - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    _BOX, 1, cv2.LINE_AA)
        for g, gate in enumerate(course.gates):
            amp = float(gm.amplitude_rad[i, g])
            th = np.linspace(-amp, amp, 31)
            rod = float(gm.rod_length_m[i, g])
            piv = gm.pivot_m[i, g]
            arc = np.stack([piv[0] + 0 * th, piv[1] + rod * np.sin(th), piv[2] - rod * np.cos(th)])
            pts = view.px(arc[0], arc[axis])
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, _ARC, 2, cv2.LINE_AA)
            c = centres[g]
            colour = _TARGET if g == int(core.target[i]) else _GATE
            half = gate.opening_m / 2
            ends = view.px(np.array([c[0], c[0]]), np.array([c[axis] - half, c[axis] + half]))
            cv2.line(img, tuple(ends[0]), tuple(ends[1]), colour, 3, cv2.LINE_AA)
            cv2.circle(img, tuple(view.px(c[0], c[axis])), 4, colour, -1, cv2.LINE_AA)
        traj = view.px(trajectory_m[:, 0], trajectory_m[:, axis])
        if len(traj) > 1:
            cv2.polylines(img, [traj.reshape(-1, 1, 2)], False, _TRAJ, 2, cv2.LINE_AA)
        cv2.circle(img, tuple(traj[0]), 5, _START, -1, cv2.LINE_AA)
        cv2.circle(img, tuple(traj[-1]), 3, _TRAJ, -1, cv2.LINE_AA)
    return img
