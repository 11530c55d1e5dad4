"""``kfrl-sitl --camera-only``: the pose an existing autopilot reports, for the camera streamer.

- Only the autopilot's messages count: system ``sysid`` and component ``compid`` (PX4's
  autopilot is component 1). Anyone else's LOCAL_POSITION_NED or ATTITUDE on the port is
  ignored and counted (``foreign``).
- It asks for LOCAL_POSITION_NED and ATTITUDE at the camera rate with
  MAV_CMD_SET_MESSAGE_INTERVAL (511; param1 message id, param2 interval in us), because a real
  PX4's GCS link streams LOCAL_POSITION_NED at 1 Hz outside SITL. The request goes out after
  the autopilot's first heartbeat (udpin learns its address from it), and again once a second
  for each stream that is not arriving fresh (the ACK does not name the message, the stream
  itself is the answer; a lost request or a reboot is repaired the same way).
- The pose is stale when either message is older than ``max_age_s`` (0.2 s) on this host's
  clock (receive time: the autopilot's boot clock is another clock). Stale, ``pose()`` returns
  None, so nothing is rendered, and each skipped frame is counted (``stale_frames``); the
  change each way is said on stderr once, not per frame.
- ``stabilised=False``: the pose carries ATTITUDE's roll and pitch too, for a camera fixed to
  the body (``camera.stabilised = false`` in the daemon's flight TOML means the same camera).
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

M = mavlink
MAX_POSE_AGE_S = 0.2
_REQUEST_RETRY_S = 1.0
_WANTED = (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE)


class PoseSource:
    """Feeds on MAVLink messages (``on_message``, one reader thread); ``pose()`` from the
    camera thread."""

    def __init__(self, conn: Any, sysid: int, rate_hz: float, stabilised: bool = True,
                 compid: int = 1, max_age_s: float = MAX_POSE_AGE_S,
                 clock: Callable[[], float] = time.monotonic, err: TextIO = sys.stderr) -> None:
        self.conn, self.sysid, self.compid = conn, sysid, compid
        self.interval_us = round(1e6 / rate_hz)
        self.stabilised, self.max_age_s = stabilised, max_age_s
        self.clock, self.err = clock, err
        self._lock = threading.Lock()
        self._pos: np.ndarray | None = None
        self._att = (0.0, 0.0, 0.0)  # roll, pitch, yaw
        self._t_pos = self._t_att = -np.inf
        self.requests_sent = 0
        self._requested: set[int] = set()
        self._next_request_s = -np.inf
        self._heard = False
        self.foreign = 0
        self.stale_frames = 0
        self._stale_reported = False

    # --- the reader thread -----------------------------------------------------------------
    def on_message(self, msg: Any) -> None:
        if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != self.compid:
            if msg.get_type() in ("LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT"):
                self.foreign += 1
            return
        mtype, now = msg.get_type(), self.clock()
        if mtype == "HEARTBEAT":
            self._heard = True
        elif mtype == "LOCAL_POSITION_NED":
            with self._lock:
                self._pos, self._t_pos = np.array([msg.x, msg.y, msg.z]), now
        elif mtype == "ATTITUDE":
            with self._lock:
                self._att, self._t_att = (float(msg.roll), float(msg.pitch), float(msg.yaw)), now
        self.request_streams(now)

    def request_streams(self, now_s: float) -> None:
        """SET_MESSAGE_INTERVAL for each wanted stream: once, then while it is not fresh."""
        if not self._heard or now_s < self._next_request_s:
            return
        self._next_request_s = now_s + _REQUEST_RETRY_S
        for msg_id in _WANTED:
            if msg_id in self._requested and self._fresh(msg_id, now_s):
                continue
            self._requested.add(msg_id)
            self.requests_sent += 1
            self.conn.mav.command_long_send(self.sysid, self.compid,
                                            M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                            self.interval_us, 0, 0, 0, 0, 0)

    def _fresh(self, msg_id: int, now_s: float) -> bool:
        t = self._t_pos if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED else self._t_att
        return now_s - t <= self.max_age_s

    # --- the camera thread -----------------------------------------------------------------
    def pose(self) -> tuple[Any, ...] | None:
        """(pos, yaw) or, unstabilised, (pos, yaw, roll, pitch); None when stale or absent."""
        now = self.clock()
        with self._lock:
            pos, (roll, pitch, yaw) = self._pos, self._att
            age_s = now - min(self._t_pos, self._t_att)
        if pos is None or age_s > self.max_age_s:
            if pos is not None or self._t_att > -np.inf:
                self.stale_frames += 1
                if not self._stale_reported:
                    self._stale_reported = True
                    print(f"kfrl-sitl: pose stale ({age_s:.2f} s old > {self.max_age_s} s): "
                          "not rendering", file=self.err, flush=True)
            return None
        if self._stale_reported:
            self._stale_reported = False
            print(f"kfrl-sitl: pose fresh again; {self.stale_frames} frames skipped so far",
                  file=self.err, flush=True)
        if self.stabilised:
            return pos.copy(), yaw
        return pos.copy(), yaw, roll, pitch


def read_loop(conn: Any, source: PoseSource, keep_going: Callable[[], bool]) -> None:
    """Receive until ``keep_going()`` is False (checked at least every 0.1 s)."""
    while keep_going():
        msg = conn.recv_match(blocking=True, timeout=0.1)
        if msg is None:
            source.request_streams(source.clock())
            continue
        source.on_message(msg)
