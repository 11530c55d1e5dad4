"""The mock's MAVLink behaviour seen by a raw pymavlink client on the API port (server-side
rules that MAVSDK would hide: encodings, refusals, silences, rates)."""

from __future__ import annotations

import math
import socket
import struct
import time
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.flight_model import YAW_RATE_DEAD_TIME_S, YAW_RATE_LAG_TAU_S
from sitl.mock_px4 import PX4_MODES

pytestmark = pytest.mark.integration

M = mavlink
GCS_SYSID, GCS_COMPID = 245, 190
#: BODY_NED velocity (all three axes: PX4 drops a body velocity with any axis ignored), no yaw.
BODY_VELOCITY_MASK = 0b1101_1100_0111
#: velocity (zero) and yaw rate; position, acceleration and yaw ignored.
YAW_RATE_MASK = 0b0101_1100_0111


class Client:
    """Listens where MAVSDK would (the API port) and talks to the mock's bound port."""

    def __init__(self, api_port: int, mock_port: int, sysid: int = GCS_SYSID) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", api_port))
        self.sock.settimeout(0.05)
        self.dest = ("127.0.0.1", mock_port)
        self.tx = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=GCS_COMPID)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True

    def close(self) -> None:
        self.sock.close()

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.tx), self.dest)
        self.tx.seq = (self.tx.seq + 1) % 256

    def recv(self, timeout_s: float, types: set[str] | None = None) -> list[tuple[float, Any]]:
        """Every message (arrival time, msg) of ``types`` within ``timeout_s``."""
        out: list[tuple[float, Any]] = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            t = time.monotonic()
            for m in self.rx.parse_buffer(data) or []:
                if types is None or m.get_type() in types:
                    out.append((t, m))
        return out

    def wait(self, mtype: str, timeout_s: float = 2.0, pred: Any = None) -> Any | None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for _t, m in self.recv(0.05, {mtype}):
                if pred is None or pred(m):
                    return m
        return None

    def command(self, cmd: int, *params: float, timeout_s: float = 1.0) -> Any | None:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(self.tx.command_long_encode(1, 1, cmd, 0, *p))
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)

    def velocity(self, vn: float, ve: float, vd: float, frame: int = M.MAV_FRAME_LOCAL_NED) -> None:
        self.send(self.tx.set_position_target_local_ned_encode(
            0, 1, 1, frame, 2503, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0.0, 0.0))


@pytest.fixture
def client(mock):
    c = Client(mock.api_port, mock.mock.mavlink_port)
    yield c
    c.close()


def _set_mode_params(name: str) -> tuple[float, float, float]:
    main, sub = PX4_MODES[name]
    return (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub))


def test_heartbeat_is_a_px4_quadrotor_with_px4_mode_encoding(client, mock):
    first: list[tuple[float, Any]] = []
    deadline = time.monotonic() + 2.5
    while not first and time.monotonic() < deadline:
        first = client.recv(0.05, {"HEARTBEAT"})
    t_hb, hb = first[0] if first else (0.0, None)
    assert hb is not None and hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4)
    assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == 0x03040000  # HOLD = AUTO_LOITER
    # PX4's HEARTBEAT is a constant 1 Hz stream: an arm and mode changes add none, so the
    # armed heartbeat is the next 1 Hz one, and the spacing stays 1 s throughout.
    client.recv(0.3)
    client.send(client.tx.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1.0,
                                              0, 0, 0, 0, 0, 0))
    for name in ("TAKEOFF", "LAND", "HOLD"):
        client.send(client.tx.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                  *_set_mode_params(name), 0, 0, 0, 0))
    got = client.recv(2.5, {"HEARTBEAT", "COMMAND_ACK"})
    acks = [m for _t, m in got if m.get_type() == "COMMAND_ACK"]
    assert acks and acks[0].result == M.MAV_RESULT_ACCEPTED
    assert (acks[0].target_system, acks[0].target_component) == (GCS_SYSID, GCS_COMPID)
    beats = [t for t, m in got if m.get_type() == "HEARTBEAT"]
    assert len(beats) in (2, 3)
    spacing = np.diff([t_hb, *beats])
    assert spacing == pytest.approx(np.ones(len(spacing)), abs=0.1)  # an extra beat: << 1 s
    armed = [m for _t, m in got if m.get_type() == "HEARTBEAT"
             and m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED]
    assert armed and armed[0].custom_mode == 0x03040000  # the last mode asked for: HOLD


def test_mode_encodings_for_every_mode(client, mock):
    mock.ctl.reset(position_m=[0, 0, -3], hovering=True)
    expected = {"HOLD": 0x03040000, "LAND": 0x06040000, "RTL": 0x05040000}
    for name, custom in expected.items():
        ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params(name))
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, name
        hb = client.wait("HEARTBEAT", 1.1, lambda m, c=custom: m.custom_mode == c)
        assert hb is not None, name
    # The manual modes (PX4's px4_custom_mode.h) need RC: refused over MAVLink, with PX4's
    # STATUSTEXT; an operator (the control port) can still take over to each.
    manual = {"MANUAL": 0x00010000, "ALTCTL": 0x00020000, "POSCTL": 0x00030000,
              "ACRO": 0x00050000, "STABILIZED": 0x00070000}
    for name, custom in manual.items():
        ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params(name))
        assert ack is not None and ack.result == M.MAV_RESULT_TEMPORARILY_REJECTED, name
        assert mock.ctl.status()["mode"] == "RTL"
        mock.ctl.set_mode(name)
        hb = client.wait("HEARTBEAT", 1.1, lambda m, c=custom: m.custom_mode == c)
        assert hb is not None, name
        mock.ctl.set_mode("RTL")
    texts = [e["text"] for e in mock.ctl.ground_truth()["events"] if e["kind"] == "statustext"]
    assert "Switching to Altitude is currently not possible" in texts
    ack = client.command(M.MAV_CMD_DO_SET_MODE, float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 9, 9)
    assert ack is not None and ack.result == M.MAV_RESULT_UNSUPPORTED


def test_offboard_needs_a_fresh_setpoint_stream(client, mock):
    mock.ctl.reset(position_m=[0, 0, -3], hovering=True)
    ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
    assert ack is not None and ack.result != M.MAV_RESULT_ACCEPTED
    assert mock.ctl.status()["mode"] == "HOLD"
    for _ in range(4):
        client.velocity(0, 0, 0)
        time.sleep(0.05)
    ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    assert mock.ctl.status()["mode"] == "OFFBOARD"


def test_arming_refused_while_offboard_selected_without_setpoints(client, mock):
    for _ in range(3):
        client.velocity(0, 0, 0)
        time.sleep(0.05)
    ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    time.sleep(0.7)  # the stream is now stale (and on the ground the failsafe holds)
    mock.ctl.set_mode("OFFBOARD")  # an operator selects OFFBOARD again without a stream
    ack = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack is not None and ack.result == M.MAV_RESULT_DENIED
    assert mock.ctl.status()["armed"] is False


def test_disarm_in_the_air_needs_the_force_magic(client, mock):
    mock.ctl.reset(position_m=[0, 0, -3], hovering=True)
    ack = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
    assert ack is not None and ack.result == M.MAV_RESULT_DENIED
    assert mock.ctl.status()["armed"] is True
    ack = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    s0 = mock.ctl.status()
    time.sleep(0.3)
    s1 = mock.ctl.status()
    assert s1["armed"] is False
    # Motors off: it falls, gaining g per second of downward speed.
    dv = s1["velocity_m_s"][2] - s0["velocity_m_s"][2]
    assert dv == pytest.approx(9.81 * (s1["time_s"] - s0["time_s"]), abs=0.15)


def test_unknown_command_unsupported_and_foreign_target_ignored(client, mock):
    ack = client.command(M.MAV_CMD_DO_SET_SERVO, 1.0, 1500.0)
    assert ack is not None and ack.result == M.MAV_RESULT_UNSUPPORTED
    client.send(client.tx.command_long_encode(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0,
                                              0, 0, 0, 0))
    assert client.wait("COMMAND_ACK", 0.5) is None
    assert mock.ctl.status()["armed"] is False


def _param_read(client, name: str) -> Any:
    client.send(client.tx.param_request_read_encode(1, 1, name.encode(), -1))
    return client.wait("PARAM_VALUE", 1.0, lambda m: m.param_id == name)


def test_params_bytewise_int32_and_type_checked_set(client, mock):
    pv = _param_read(client, "COM_OBL_RC_ACT")
    assert pv.param_type == M.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 5
    pv = _param_read(client, "COM_OF_LOSS_T")
    assert pv.param_type == M.MAV_PARAM_TYPE_REAL32 and pv.param_value == pytest.approx(0.5)
    # By index, and the full list.
    client.send(client.tx.param_request_read_encode(1, 1, b"", pv.param_index))
    by_index = client.wait("PARAM_VALUE", 1.0)
    assert by_index.param_id == "COM_OF_LOSS_T"
    client.send(client.tx.param_request_list_encode(1, 1))
    values = client.recv(0.5, {"PARAM_VALUE"})
    assert len({m.param_id for _t, m in values}) == pv.param_count
    # A set with the wrong type: no reply and no change.
    wire4 = struct.unpack("<f", struct.pack("<i", 4))[0]
    client.send(client.tx.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 4.0, M.MAV_PARAM_TYPE_REAL32))
    assert client.wait("PARAM_VALUE", 0.5) is None
    client.send(client.tx.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire4, M.MAV_PARAM_TYPE_INT32))
    pv = client.wait("PARAM_VALUE", 1.0, lambda m: m.param_id == "COM_OBL_RC_ACT")
    assert struct.unpack("<i", struct.pack("<f", pv.param_value))[0] == 4
    assert _param_read(client, "NOPE_NOT_THERE") is None


def test_telemetry_rates_and_content(client, mock):
    mock.ctl.reset(position_m=[1.0, 2.0, -3.0], hovering=True)
    msgs = client.recv(1.0)
    counts: dict[str, int] = {}
    for _t, m in msgs:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts.get("LOCAL_POSITION_NED", 0) == pytest.approx(30, abs=4)
    assert counts.get("ODOMETRY", 0) == pytest.approx(30, abs=4)
    assert counts.get("ATTITUDE", 0) == pytest.approx(100, abs=12)
    assert counts.get("ATTITUDE_QUATERNION", 0) == pytest.approx(50, abs=6)
    assert counts.get("SYS_STATUS", 0) == pytest.approx(5, abs=1)
    assert counts.get("EXTENDED_SYS_STATE", 0) == pytest.approx(5, abs=1)
    lpn = [m for _t, m in msgs if m.get_type() == "LOCAL_POSITION_NED"][-1]
    assert (lpn.x, lpn.y, lpn.z) == pytest.approx((1.0, 2.0, -3.0), abs=0.05)
    gpi = [m for _t, m in msgs if m.get_type() == "GLOBAL_POSITION_INT"][-1]
    assert gpi.relative_alt == pytest.approx(3000, abs=50)
    # 1 m north of home is 1/111 km in latitude.
    assert (gpi.lat - round(mock.mock.config.home_lat_deg * 1e7)) == pytest.approx(90, abs=2)
    ess = [m for _t, m in msgs if m.get_type() == "EXTENDED_SYS_STATE"][-1]
    assert ess.landed_state == M.MAV_LANDED_STATE_IN_AIR
    # SET_MESSAGE_INTERVAL changes a rate; REQUEST_MESSAGE answers once.
    ack = client.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e5)
    assert ack.result == M.MAV_RESULT_ACCEPTED
    n = len(client.recv(1.0, {"LOCAL_POSITION_NED"}))
    assert n == pytest.approx(10, abs=2)
    client.send(client.tx.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                              M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    av = [m for _t, m in client.recv(0.5, {"AUTOPILOT_VERSION"})]
    assert len(av) == 1 and av[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def test_timesync_and_ping_answered(client, mock):
    client.send(client.tx.timesync_encode(0, 123456789))
    ts = client.wait("TIMESYNC", 1.0, lambda m: m.ts1 == 123456789)
    assert ts is not None and ts.tc1 > 0
    client.send(client.tx.ping_encode(42, 7, 0, 0))
    ping = client.wait("PING", 1.0, lambda m: m.seq == 7)
    assert ping is not None and ping.time_usec == 42 and ping.target_system == GCS_SYSID


def test_body_frame_velocity_rotates_with_yaw_and_setpoints_are_recorded(client, mock):
    mock.ctl.reset(position_m=[0, 0, -3], hovering=True)
    for _ in range(3):
        client.velocity(0, 0, 0)
        time.sleep(0.05)
    client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
    # Yaw to east (90 deg) with LOCAL_NED, then 1 m/s "forward" in BODY_NED must go east. (PX4's
    # yaw rate loop overshoots a step this large: 5 s to settle.)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 5.0:
        client.send(client.tx.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, 2503, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.pi / 2, 0))
        time.sleep(0.05)
    t_body = time.monotonic()
    while time.monotonic() - t_body < 2.0:
        client.send(client.tx.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_BODY_NED, BODY_VELOCITY_MASK, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0))
        time.sleep(0.05)
    st = mock.ctl.status()
    assert st["yaw_rad"] == pytest.approx(math.pi / 2, abs=0.05)
    v = np.array(st["velocity_m_s"])
    assert v[1] > 0.5 and abs(v[0]) < 0.1
    sps = mock.ctl.setpoints(since_s=t_body)
    assert len(sps) == pytest.approx(40, abs=6)
    assert all(s["frame"] == M.MAV_FRAME_BODY_NED and s["type_mask"] == BODY_VELOCITY_MASK
               for s in sps)
    assert all(t_body <= s["t_s"] <= time.monotonic() for s in sps)


def _stream_then_offboard(client, n: int = 4) -> None:
    for _ in range(n):
        client.velocity(0, 0, 0)
        time.sleep(0.05)
    ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED


def test_offboard_loss_without_rc_holds_then_returns(client, mock):
    mock.ctl.reset(position_m=[0, 0, -3], hovering=True)
    mock.ctl.set_param("COM_OBL_RC_ACT", 0)  # Position: needs RC, which the mock has none of
    _stream_then_offboard(client)
    time.sleep(1.9)
    changes = [m for m in mock.ctl.ground_truth()["mode_changes"]
               if m["reason"].startswith("failsafe")]
    last_sp = mock.ctl.setpoints()[-1]["t_s"]
    assert [m["to"] for m in changes[-2:]] == ["HOLD", "RTL"]
    assert changes[-2]["t_s"] - last_sp == pytest.approx(0.5, abs=0.1)
    assert changes[-1]["t_s"] - changes[-2]["t_s"] == pytest.approx(1.0, abs=0.1)


def test_geofence_breach_holds(client, mock):
    mock.ctl.reset(position_m=[59.0, 0, -3], hovering=True)
    _stream_then_offboard(client)
    t0 = time.monotonic()
    while mock.ctl.status()["mode"] == "OFFBOARD" and time.monotonic() - t0 < 4.0:
        client.velocity(2.0, 0, 0)
        time.sleep(0.05)
    st = mock.ctl.status()
    assert st["mode"] == "HOLD"  # GF_ACTION = 2
    assert st["position_m"][0] == pytest.approx(60.0, abs=0.3)  # GF_MAX_HOR_DIST = 60 m
    events = mock.ctl.ground_truth()["events"]
    assert any(e["kind"] == "geofence" for e in events)


def test_flying_through_a_gate_records_the_pass_against_the_true_centre(client, mock):
    from sitl.world import GateMotions

    gt = mock.ctl.ground_truth()
    g0 = gt["gates"][0]
    motions = GateMotions(*(np.array(v, dtype=float).reshape(s) for v, s in (
        (g0["pivot_m"], (1, 1, 3)), (g0["rod_length_m"], (1, 1)), (g0["amplitude_rad"], (1, 1)),
        (g0["omega_rad_s"], (1, 1)), (g0["phase_rad"], (1, 1)))))
    mock.ctl.reset(position_m=[6.0, 0, -2.5], hovering=True)
    _stream_then_offboard(client)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.5:
        client.velocity(2.0, 0, 0)
        time.sleep(0.05)
    traj = mock.ctl.trajectory(since_s=t0)
    assert len(traj) == pytest.approx(50 * (time.monotonic() - t0), rel=0.15)  # 50 Hz
    assert traj[-1]["x_m"] > 8.0 and traj[-1]["mode"] == "OFFBOARD"
    passes = [p for p in mock.ctl.ground_truth()["gate_passes"] if p["t_s"] > t0]
    assert len(passes) == 1 and passes[0]["gate_index"] == 0 and passes[0]["direction"] == 1
    p = passes[0]
    centre = motions.centres_m(p["t_s"] - gt["t0_monotonic_s"])[0, 0]
    assert p["centre_m"] == pytest.approx(centre.tolist(), abs=1e-9)
    miss = float(np.linalg.norm(np.array(p["position_m"]) - centre))
    assert p["miss_m"] == pytest.approx(miss, abs=1e-9)
    assert p["position_m"][0] == pytest.approx(8.0, abs=1e-6)
    # Inside the square opening of the gate as it hangs then: in its swung face (the camera
    # draws the frame turned by the swing too), not in the world's y and z.
    R = motions.rotations(p["t_s"] - gt["t0_monotonic_s"])[0, 0]
    offset = R.T @ (np.array(p["position_m"]) - centre)
    assert p["offset_m"] == pytest.approx(offset.tolist(), abs=1e-9)
    assert p["inside_opening"] == (abs(offset[1]) <= 0.75 and abs(offset[2]) <= 0.75)


def _ping_round_trip_s(client, seq: int) -> float:
    t0 = time.monotonic()
    client.send(client.tx.ping_encode(1, seq, 0, 0))
    arrivals = [t for t, m in client.recv(1.0, {"PING"}) if m.seq == seq]
    assert arrivals
    return arrivals[0] - t0


def test_delay_adds_latency_both_ways(client, mock):
    assert _ping_round_trip_s(client, 1) < 0.05
    mock.ctl.delay(0.3)
    assert _ping_round_trip_s(client, 2) == pytest.approx(0.6, abs=0.06)
    # Telemetry still flows, just late: a LOCAL_POSITION_NED's stamp is ~0.3 s old on arrival.
    msgs = client.recv(0.5, {"LOCAL_POSITION_NED"})
    assert len(msgs) > 10
    t0_s = mock.ctl.status()["t0_s"]
    ages = [t - (t0_s + m.time_boot_ms / 1000.0) for t, m in msgs]
    assert np.median(ages) == pytest.approx(0.3, abs=0.03)
    mock.ctl.delay(0.0)
    time.sleep(0.4)
    assert _ping_round_trip_s(client, 3) < 0.05
    with pytest.raises(Exception, match="delay must be in"):
        mock.ctl.delay(-1)


def _offboard_send(client, mask: int, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), yaw=0.0,
                   yaw_rate=0.0, duration_s: float = 1.0) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < duration_s:
        client.send(client.tx.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, *pos, *vel, 0, 0, 0, yaw, yaw_rate))
        time.sleep(0.05)


def test_position_and_yaw_rate_setpoints(client, mock):
    mock.ctl.reset(position_m=[0, 0, -3], hovering=True)
    _stream_then_offboard(client)
    # Position only (velocity, acceleration, yaw and yaw rate ignored): 3576.
    _offboard_send(client, 3576, pos=(2.0, -1.0, -4.0), duration_s=6.0)
    st = mock.ctl.status()
    assert st["position_m"] == pytest.approx([2.0, -1.0, -4.0], abs=0.15)
    # Zero velocity and a yaw rate (yaw ignored): 0.5 rad/s for 1 s, then 5 rad/s clipped to
    # MC_YAWRATE_MAX, 200 deg/s: PX4's attitude controller's limit, which is what applies in
    # offboard (MPC_YAWRAUTO_MAX limits the auto modes only; tests/sitl/test_yaw.py). A yaw
    # rate alone is no setpoint on PX4: see the NaN tests.
    # The vehicle's rate follows the setpoint's through PX4's rate loop, late by its dead time
    # plus its lag (sitl/flight_model.py): that much of each second's turn is missing.
    late_s = YAW_RATE_DEAD_TIME_S + YAW_RATE_LAG_TAU_S
    y0 = mock.ctl.status()["yaw_rad"]
    _offboard_send(client, YAW_RATE_MASK, yaw_rate=0.5, duration_s=1.0)
    y1 = mock.ctl.status()["yaw_rad"]
    assert y1 - y0 == pytest.approx(0.5 * (1.0 - late_s), abs=0.1)
    _offboard_send(client, YAW_RATE_MASK, yaw_rate=5.0, duration_s=2.0)
    y2 = mock.ctl.status()["yaw_rad"]
    att = [m for _t, m in client.recv(0.1, {"ATTITUDE"})]
    max_rate = math.radians(200.0)
    assert att and att[-1].yawspeed == pytest.approx(max_rate, rel=0.01)
    assert (y2 - y1) % (2 * math.pi) == pytest.approx(
        2.0 * max_rate - (max_rate - 0.5) * late_s, abs=0.5)
    # An unknown frame is not a setpoint (counted, and does not keep offboard alive).
    before = mock.ctl.status()["counters"]["setpoints_rejected"]
    client.send(client.tx.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_GLOBAL, 2503, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))
    time.sleep(0.1)
    assert mock.ctl.status()["counters"]["setpoints_rejected"] == before + 1


def test_camera_frames_stream_decodable_jpegs():
    import cv2

    from tests.sitl.conftest import InProcessMock

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    m = InProcessMock(camera="frames", camera_port=sock.getsockname()[1], static_gates=True)
    try:
        m.ctl.reset(position_m=[0, 0, -2.5], hovering=True)
        got = []
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            try:
                data = sock.recv(70_000)
                got.append((time.monotonic(), data))
            except TimeoutError:
                pass
        assert len(got) == pytest.approx(20, abs=5)
        t_rx, d = got[-1]
        magic, _v, _f, _r, _fid, t_cap, length = struct.unpack_from("<4sBBHIdI", d)
        assert magic == b"KFRF" and length == len(d) - 24
        assert 0.0 <= t_rx - t_cap < 0.1  # capture time is the shared monotonic clock
        img = cv2.imdecode(np.frombuffer(d[24:], np.uint8), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.shape[:2] == (480, 640)
        assert img.std() > 5  # a scene, not a blank frame: the gates are in view
    finally:
        m.close()
        sock.close()
