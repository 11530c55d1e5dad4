"""F20 (a foreign MAVLink system on our port; every socket on loopback) and F21 (garbage, huge,
truncated datagrams flooding the camera port), in one flight.

The foreign process speaks MAVLink as system 2 (an "autopilot" in POSCTL, a position 100 m
away, mode and arm commands) on the daemon's MAVSDK port from before the daemon connects: the
daemon must bind the configured autopilot (sysid 1) and ignore everything from system 2, or
the flight would end in a takeover, a geofence breach or a wrong connection. Once in the air,
system 2 also talks to the autopilot's own port (``FOREIGN_AP``): the autopilot must deny its
disarm and neither act on nor answer what is aimed elsewhere. An unsigned mode change (to Hold) aimed at
the autopilot *is* obeyed (PX4 without signing obeys any system id); what the daemon then does
is ``test_F20_foreign_mode_change_to_the_autopilot_is_a_takeover``'s."""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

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

# System 2 on the autopilot's own MAVLink port (the mock's), once the vehicle is in the air.
# A disarm that is not forced: PX4 denies it in the air, from any system. Commands and a
# setpoint aimed at another system or at the companion: PX4 neither acts on nor answers them.
# What it sent and the COMMAND_ACKs it got back go to a JSON file after every round.
FOREIGN_AP = r"""
import json, os, sys, time
from pymavlink import mavutil
M = mavutil.mavlink
ap = mavutil.mavlink_connection(f"udpout:127.0.0.1:{sys.argv[1]}", source_system=2,
                                source_component=1)
sent = {"disarm": 0, "elsewhere": 0}
acks = {}
t0 = time.monotonic()
while True:
    ms = int((time.monotonic() - t0) * 1e3)
    ap.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)
    sent["disarm"] += 1
    ap.mav.command_long_send(3, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
    ap.mav.command_long_send(1, 195, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0)
    ap.mav.set_position_target_local_ned_send(ms, 3, 1, M.MAV_FRAME_LOCAL_NED, 0b110111000111,
                                              0, 0, 0, 5.0, 5.0, 0, 0, 0, 0, 0, 0)
    sent["elsewhere"] += 3
    time.sleep(0.1)
    while (msg := ap.recv_match(type="COMMAND_ACK", blocking=False)) is not None:
        if msg.target_system == 2:
            key = f"{msg.command}:{msg.result}"
            acks[key] = acks.get(key, 0) + 1
    with open(sys.argv[2] + ".tmp", "w") as fh:
        json.dump({"sent": sent, "acks": acks}, fh)
    os.replace(sys.argv[2] + ".tmp", sys.argv[2])
"""
MAV_CMD_COMPONENT_ARM_DISARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
MAV_RESULT_DENIED = mavlink.MAV_RESULT_DENIED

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
    seen: dict[str, Any] = {}
    report_path = tmp_path / "foreign_ap.json"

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
        seen["foreign0"] = ctl.status()["counters"]["foreign_messages"]
        procs.append(subprocess.Popen(
            [sys.executable, "-c", FOREIGN_AP, str(mock.ready["mavlink_port"]), str(report_path)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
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
        foreign_alive = [p.poll() is None for p in procs]
        report = json.loads(report_path.read_text())  # written before the mock's final status
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=5)
    assert foreign_alive == [True, True]  # system 2 talked on both ports to the end
    # F20: obeyed only sysid 1: the flight ended normally, not by the foreign "POSCTL" (a
    # takeover), its far position (a geofence breach) or its disarm commands.
    assert f.code == daemon.EXIT_OK and f.daemon.exit_reason == "done"
    assert len(f.daemon.gates_passed) == 2
    connected = [r for r in f.events("progress") if r["msg"] == "connected"]
    assert connected and connected[0]["t"] > f.marks["sysid1_back"]  # waited for sysid 1
    # Bound to sysid 1 for real: the daemon flew on the autopilot's state, never on system 2's
    # (POSCTL, a position 100 m away), from its first tick with a pose to its last.
    ticks = [r for r in f.records() if r.get("kind") == "tick"]
    assert ticks and all(math.hypot(r["pos"][0], r["pos"][1]) < 30.0 for r in ticks)
    assert all(r["mode"] != "POSCTL" for r in ticks)
    assert all(m["to"] != "POSCTL" for m in f.truth["mode_changes"])
    # The autopilot heard system 2 on its own port: every disarm answered DENIED (to system
    # 2), nothing else answered; what was aimed elsewhere counted as foreign and not acted on;
    # the vehicle never disarmed.
    n_disarm = report["sent"]["disarm"]
    denied_key = f"{MAV_CMD_COMPONENT_ARM_DISARM}:{MAV_RESULT_DENIED}"
    assert n_disarm >= 20, report
    assert set(report["acks"]) == {denied_key}, report
    assert report["acks"][denied_key] >= n_disarm - 2, report  # the last round's may be in flight
    foreign = f.truth["final"]["counters"]["foreign_messages"] - seen["foreign0"]
    assert foreign >= report["sent"]["elsewhere"] - 9, (foreign, report)  # <= 3 rounds late
    assert not [e for e in f.truth["events"] if e["kind"] == "disarmed"]
    assert f.truth["final"]["armed"]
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


def test_F20_foreign_mode_change_to_the_autopilot_is_a_takeover(tmp_path: Path,
                                                                 model_paths) -> None:
    """Without MAVLink signing the autopilot obeys a mode change from any system (PX4 does; so
    does the mock): system 2 switches it to Hold mid-flight (a mode PX4 enters without RC;
    POSCTL it refuses without manual control). The daemon cannot tell that from an operator,
    and must treat it as one: stop commanding, zero as its last word, exit 11 and never ask for
    a mode again (docs/safety.md: what signing would add)."""
    from pymavlink import mavutil

    def foreign_mode_change(mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(1.0)
        m = mavutil.mavlink_connection(f"udpout:127.0.0.1:{mock.ready['mavlink_port']}",
                                       source_system=2, source_component=1)
        try:
            marks["foreign"] = ctl.status()["time_s"]
            m.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3, 0, 0, 0, 0)
            ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
            marks["result"] = -1 if ack is None else ack.result
        finally:
            m.close()

    f = fly(tmp_path, model_paths["pursuit"], seed=5, fault=foreign_mode_change, settle_s=1.0)
    assert f.marks["result"] == mavlink.MAV_RESULT_ACCEPTED  # obeyed: no signing
    assert f.code == daemon.EXIT_TAKEOVER and f.daemon.exit_reason == "takeover"
    later = f.modes_after(f.marks["foreign"])
    assert [m["to"] for m in later] == ["HOLD"]  # and nothing from the daemon afterwards
    assert f.final_mode == "HOLD"
    finish = f.events("finish")
    assert finish and finish[0]["t"] - f.marks["foreign"] < 1.5
    assert f.setpoints and all(
        sp["vx_m_s"] == sp["vy_m_s"] == sp["vz_m_s"] == 0.0
        for sp in f.setpoints if sp["t_s"] > finish[0]["t"] + 0.06)
    assert_setpoints_safe(f.setpoints)
