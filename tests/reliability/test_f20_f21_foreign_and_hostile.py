"""F20 (a foreign MAVLink system on our port; every socket on loopback) and F21 (garbage, huge,
truncated datagrams flooding the camera port), in one flight.

The foreign process speaks MAVLink as system 2 (an "autopilot" in POSCTL, a position 100 m
away, mode and arm commands) on the daemon's MAVSDK port from before the daemon connects: the
daemon must bind the configured autopilot (sysid 1) and ignore everything from system 2, or
the flight would end in a takeover, a geofence breach or a wrong connection."""

from __future__ import annotations

import random
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import assert_setpoints_safe, fly, wait_offboard
from ._hostile import HOSTILE_KINDS, hostile, sender

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

FOREIGN = r"""
import sys, time
from pymavlink import mavutil
m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sys.argv[1]}", source_system=2,
                               source_component=1)
M = mavutil.mavlink
POSCTL = 3 << 16
t0 = time.monotonic()
k = 0
while time.monotonic() - t0 < float(sys.argv[2]):
    m.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4,
                         M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED,
                         POSCTL, M.MAV_STATE_ACTIVE)
    ms = int((time.monotonic() - t0) * 1e3)
    m.mav.local_position_ned_send(ms, 100.0, 50.0, -30.0, 5.0, 5.0, 5.0)
    # Commands aimed at the companion (us) and at the real autopilot, from system 2.
    m.mav.command_long_send(1, 195, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
    m.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    k += 1
    time.sleep(0.1)
print(k)
"""

LOOPBACK_V4 = "0100007F"
LOOPBACK_V6 = "00000000000000000000000001000000"


def socket_addresses(pid: int | str) -> list[tuple[str, str]]:
    """(proto, local address hex) of every inet socket of process ``pid`` (/proc, no psutil)."""
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = (fd_dir / fd.name).readlink()
        except OSError:
            continue
        if str(target).startswith("socket:["):
            inodes.add(str(target)[8:-1])
    out = []
    for proto in ("udp", "udp6", "tcp", "tcp6"):
        try:
            lines = Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if cols[9] in inodes:
                out.append((proto, cols[1].split(":")[0]))
    return out


def rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError("no VmRSS")


def test_F20_F21_foreign_system_and_hostile_datagrams(tmp_path: Path, model_paths) -> None:
    procs: list[subprocess.Popen] = []
    sent: dict[str, int] = {}
    seen: dict[str, list] = {}

    def start_foreign(mock, ctl) -> None:
        # The real autopilot goes quiet first, so system 2 is all the daemon hears when it
        # starts looking: a daemon taking the first autopilot would bind the impostor.
        ctl.drop_all(True)
        procs.append(subprocess.Popen(
            [sys.executable, "-c", FOREIGN, str(mock.ready["api_port"]), "60"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        time.sleep(0.5)

    def flood(mock, ctl, marks) -> None:
        time.sleep(2.0)  # the daemon has been hearing only system 2 for 2 s
        marks["sysid1_back"] = ctl.status()["time_s"]
        ctl.drop_all(False)
        wait_offboard(ctl)
        seen["ours"] = socket_addresses("self")
        seen["mock"] = socket_addresses(mock.proc.pid)
        marks["rss0_kib"] = rss_kib()
        rng = random.Random(21)
        t_end = time.monotonic() + 3.0
        with sender(mock.camera_port) as s:
            while time.monotonic() < t_end:
                kind = HOSTILE_KINDS[rng.randrange(len(HOSTILE_KINDS))]
                try:
                    s.send(hostile(rng, kind))
                    sent[kind] = sent.get(kind, 0) + 1
                except OSError:
                    sent["send_failed"] = sent.get("send_failed", 0) + 1  # kernel buffer full
                time.sleep(0.002)
        marks["rss1_kib"] = rss_kib()

    try:
        f = fly(tmp_path, model_paths["pursuit"], seed=7, before=start_foreign, fault=flood)
        foreign_alive = procs[0].poll() is None
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=5)
    assert foreign_alive  # system 2 talked on our port for the whole flight
    # F20: obeyed only sysid 1: the flight ended normally, not by the foreign "POSCTL" (a
    # takeover), its far position (a geofence breach) or its disarm command.
    assert f.code == daemon.EXIT_OK and f.daemon.exit_reason == "done"
    assert len(f.daemon.gates_passed) == 2
    assert f.daemon.vehicle is not None and f.daemon.vehicle.sysid == 1
    connected = [r for r in f.events("progress") if r["msg"] == "connected"]
    assert connected and connected[0]["t"] > f.marks["sysid1_back"]  # waited for sysid 1
    assert all(m["to"] != "POSCTL" for m in f.truth["mode_changes"])
    assert all(sp["sysid"] == 1 for sp in f.setpoints)
    # F20: every inet socket of the daemon (this process) and of the mock is on loopback.
    assert seen["ours"] and seen["mock"]
    for who in ("ours", "mock"):
        for proto, addr in seen[who]:
            assert addr in (LOOPBACK_V4, LOOPBACK_V6), (who, proto, addr)
    # F21: dropped and counted, no crash, memory bounded.
    c = f.daemon.counters
    n_sent = sum(v for k, v in sent.items() if k != "send_failed")
    assert n_sent > 500
    assert c.datagrams_received == (c.frames + c.bad_datagrams + c.datagrams_superseded
                                    + c.datagrams_unparsed)
    assert c.datagrams_unparsed <= 2  # at most one waiting and one mid-parse at the end
    assert c.bad_datagrams + c.datagrams_superseded >= 0.5 * n_sent
    assert c.bad_datagrams > 100 and set(c.bad_by_reason) >= {"magic"}
    grown_mib = (f.marks["rss1_kib"] - f.marks["rss0_kib"]) / 1024
    assert grown_mib < 20, f"RSS grew {grown_mib:.1f} MiB over {n_sent} hostile datagrams"
    assert_setpoints_safe(f.setpoints)
