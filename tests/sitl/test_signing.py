"""MAVLink 2 signing in the mock (sitl.signing): the key file, what is refused unsigned, what
is still accepted, SETUP_SIGNING, and the same foreign command refused only with a key.

Every client here is plain pymavlink on the autopilot's own port (the mock's bound socket),
which is where a foreign system on the link is heard by the autopilot."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from sitl.commander import PX4_MODES
from sitl.mock_px4 import MockConfig, MockPX4
from sitl.signing import (
    UNSIGNED_ALLOWED,
    key_from_passphrase,
    read_key_file,
    signing_timestamp_now,
    write_key_file,
    write_router_keys,
)
from tests.sitl.conftest import free_udp_port

M = mavlink
KEY = key_from_passphrase("kfrl test passphrase")
RTL_MAIN, RTL_SUB = PX4_MODES["RTL"]


class Client:
    """A pymavlink peer sending to the mock's own port and hearing the mock's stream."""

    def __init__(self, mock: MockPX4, listen_port: int, sysid: int = 255,
                 key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{listen_port}",
                                               source_system=sysid, source_component=190)
        self.conn.mav.srcSystem = sysid
        self.target = ("127.0.0.1", mock.mavlink_port)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.conn.mav)
        self.conn.mav.seq = (self.conn.mav.seq + 1) % 256
        self.conn.port.sendto(buf, self.target)

    def ack(self, command: int, timeout_s: float = 1.0) -> Any:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            m = self.conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
            if m is not None and m.command == command:
                return m
        return None

    def heartbeat(self, timeout_s: float = 3.0) -> Any:
        return self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout_s)

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def keyfile(tmp_path: Path) -> Path:
    p = tmp_path / "mavlink" / ".secret"
    p.parent.mkdir()
    write_key_file(p, KEY, signing_timestamp_now())
    return p


def _mock(key_path: Path | None) -> tuple[MockPX4, int]:
    port = free_udp_port()
    return MockPX4(MockConfig(api_port=port, signing_key_path=key_path)).start(), port


@pytest.fixture
def signed_mock(keyfile: Path) -> Iterator[tuple[MockPX4, int]]:
    m, port = _mock(keyfile)
    yield m, port
    m.stop()


def test_key_file_round_trip_and_off_states(tmp_path: Path) -> None:
    p = tmp_path / "k"
    assert read_key_file(p) is None  # no file: off
    write_key_file(p, KEY, 1234)
    assert read_key_file(p) == (KEY, 1234)
    assert len(p.read_bytes()) == 40 and (p.stat().st_mode & 0o777) == 0o600
    write_key_file(p, bytes(32), 0)
    assert read_key_file(p) is None  # all zeros: off
    p.write_bytes(KEY[:20])
    assert read_key_file(p) is None  # short: off
    with pytest.raises(ValueError, match="key"):
        write_key_file(p, KEY[:31], 0)


def test_allowlist_is_px4s() -> None:
    assert {M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_RADIO_STATUS,
            M.MAVLINK_MSG_ID_ADSB_VEHICLE, M.MAVLINK_MSG_ID_COLLISION} == UNSIGNED_ALLOWED


def _foreign_rtl(signing: bool, tmp_path: Path) -> dict[str, Any]:
    """Hovering mock; an unsigned foreign system (255) commands RTL on the autopilot's port."""
    key_path = None
    if signing:
        key_path = tmp_path / "secret"
        write_key_file(key_path, KEY, signing_timestamp_now())
    mock, port = _mock(key_path)
    foreign = Client(mock, port)
    try:
        mock.control("reset", {"position_m": [0.0, 0.0, -3.0], "hovering": True})
        hb = foreign.heartbeat()
        assert hb is not None  # the link works both ways
        foreign.send(foreign.conn.mav.command_long_encode(
            1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128,
            RTL_MAIN, RTL_SUB, 0, 0, 0, 0))
        ack = foreign.ack(M.MAV_CMD_DO_SET_MODE)
        time.sleep(0.1)
        st = mock.status()
        return {"ack": ack, "mode": st["mode"], "armed": st["armed"],
                "rejected": st["counters"]["signature_rejected"],
                "hb_signed": bool(hb._header.incompat_flags & M.MAVLINK_IFLAG_SIGNED)}
    finally:
        foreign.close()
        mock.stop()


def test_unsigned_foreign_mode_change_refused_only_with_signing(tmp_path: Path) -> None:
    off = _foreign_rtl(False, tmp_path)
    assert off["ack"] is not None and off["ack"].result == M.MAV_RESULT_ACCEPTED
    assert off["mode"] == "RTL" and not off["hb_signed"] and off["rejected"] == 0
    on = _foreign_rtl(True, tmp_path)
    assert on["ack"] is None  # dropped before any handler: not even a DENIED
    assert on["mode"] == "HOLD" and on["armed"]
    assert on["rejected"] >= 1 and on["hb_signed"]


def test_signed_commands_accepted_and_unsigned_heartbeat_allowed(signed_mock) -> None:
    mock, port = signed_mock
    c = Client(mock, port, sysid=1, key=KEY)
    try:
        assert c.heartbeat() is not None
        c.send(c.conn.mav.heartbeat_encode(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                           0, 0, 0))
        c.conn.mav.signing.sign_outgoing = False
        c.send(c.conn.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        c.send(c.conn.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                              0, 0, 0, 0, 0, 0))
        assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) is None
        assert not mock.status()["armed"]
        c.conn.mav.signing.sign_outgoing = True
        c.send(c.conn.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                              0, 0, 0, 0, 0, 0))
        ack = c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        assert mock.status()["armed"]
        # both heartbeats were parsed (the unsigned one by the allowlist), one command refused
        assert mock.counters["signature_rejected"] == 1
    finally:
        c.close()


def test_a_wrong_key_is_refused(signed_mock) -> None:
    mock, port = signed_mock
    c = Client(mock, port, sysid=1, key=key_from_passphrase("not the key"))
    try:
        c.send(c.conn.mav.command_long_encode(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1,
                                              0, 0, 0, 0, 0, 0))
        assert c.ack(M.MAV_CMD_COMPONENT_ARM_DISARM) is None
        assert not mock.status()["armed"] and mock.counters["signature_rejected"] == 1
    finally:
        c.close()


def test_setup_signing_refused_armed_accepted_disarmed_and_persisted(tmp_path: Path) -> None:
    key_path = tmp_path / "secret"
    mock, port = _mock(key_path)  # no file yet: signing off, trust on first use
    c = Client(mock, port, sysid=1)
    try:
        assert not mock.signing.enabled
        mock.control("reset", {"position_m": [0.0, 0.0, -3.0], "hovering": True})
        c.send(c.conn.mav.setup_signing_encode(1, 1, list(KEY), signing_timestamp_now()))
        time.sleep(0.2)
        assert not mock.signing.enabled and read_key_file(key_path) is None
        assert mock.counters["setup_signing_refused"] == 1
        mock.control("reset", {})
        c.send(c.conn.mav.setup_signing_encode(1, 1, list(KEY), signing_timestamp_now()))
        time.sleep(0.2)
        assert mock.signing.enabled
        stored = read_key_file(key_path)
        assert stored is not None and stored[0] == KEY
        # now an unsigned SETUP_SIGNING (clearing the key) is itself refused
        c.send(c.conn.mav.setup_signing_encode(1, 1, [0] * 32, 0))
        time.sleep(0.2)
        assert mock.signing.enabled and mock.counters["signature_rejected"] >= 1
        # signed, it clears the key
        c.conn.setup_signing(KEY, sign_outgoing=True)
        c.send(c.conn.mav.setup_signing_encode(1, 1, [0] * 32, 0))
        time.sleep(0.2)
        assert not mock.signing.enabled and read_key_file(key_path) is None
    finally:
        c.close()
        mock.stop()



def test_router_keys_file_refuses_what_mavproxy_would_skip(tmp_path: Path) -> None:
    p = write_router_keys(tmp_path, "udpin:127.0.0.1:14541", "s3cret-phrase")
    assert p.read_text() == "127.0.0.1:14541 s3cret-phrase\n"
    assert (p.stat().st_mode & 0o777) == 0o600
    with pytest.raises(ValueError, match="whitespace"):
        write_router_keys(tmp_path, "udpin:127.0.0.1:14541", "two words")


@pytest.mark.parametrize("signed", [True, False])
def test_check_line_tells_a_signed_link_from_an_unsigned_one(tmp_path: Path, signed: bool) -> None:
    from onboard.config import LinkConfig
    from onboard.signing_check import signing_report

    key_path = None
    if signed:
        key_path = tmp_path / "secret"
        write_key_file(key_path, KEY, signing_timestamp_now())
    keys = tmp_path / "signing.keys"
    keys.write_text("127.0.0.1:1 x\n")
    keys.chmod(0o600)
    mock, port = _mock(key_path)  # streams to ``port``, where the router would forward it
    try:
        line = signing_report(LinkConfig(url=f"udpin://127.0.0.1:{port}", signing="router",
                                         signing_keys=str(keys)), listen_s=1.2)
    finally:
        mock.stop()
    if signed:
        assert "router: signed:" in line and "all signed" in line and "mode 600" in line
    else:
        assert "NOT SIGNED" in line
    keys.chmod(0o644)
    off = signing_report(LinkConfig(url=f"udpin://127.0.0.1:{port}"))
    assert off.startswith("link signing: off")
    nobody = signing_report(LinkConfig(url=f"udpin://127.0.0.1:{free_udp_port()}",
                                       signing="router", signing_keys=str(keys)), listen_s=0.3)
    assert "NOTHING heard" in nobody and "readable by others" in nobody


def test_config_refuses_a_router_not_on_loopback() -> None:
    from onboard.config import ConfigError, LinkConfig

    with pytest.raises(ConfigError, match="loopback"):
        LinkConfig(url="serial:///dev/ttyAMA0:921600", signing="router")
    with pytest.raises(ConfigError, match="'off' or 'router'"):
        LinkConfig(signing="mavproxy")
