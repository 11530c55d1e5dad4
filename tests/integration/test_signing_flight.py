"""A whole daemon flight through the signed path: daemon -> MAVSDK (unsigned, loopback) ->
MAVProxy (signs with the key) -> the mock PX4 holding the same key, while a foreign system
sends unsigned RTL and disarm commands straight to the autopilot's port all through the
flight. The flight must finish as a normal one, and every foreign command must be dropped by
the autopilot's signature check (the unsigned on/off pair is tests/sitl/test_signing.py)."""

from __future__ import annotations

import importlib.util
import time
from dataclasses import replace
from pathlib import Path

import pytest
from pymavlink import mavutil

from onboard import daemon
from onboard.config import LinkConfig
from sitl.commander import PX4_MODES
from sitl.signing import SigningRouter, key_from_passphrase, signing_timestamp_now, write_key_file
from onboard.demo import free_udp_port
from tests.onboard._daemon_support import models
from tests.reliability._flight import assert_setpoints_safe, fly, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

PASSPHRASE = "kfrl-signed-flight"
M = mavutil.mavlink


@pytest.fixture(scope="module")
def pursuit(tmp_path_factory) -> Path:
    pytest.importorskip("onnx")
    return models(tmp_path_factory.mktemp("signing-models"))["pursuit"]


def test_signed_flight_passes_and_unsigned_foreign_commands_are_dropped(
        tmp_path: Path, pursuit: Path) -> None:
    if importlib.util.find_spec("MAVProxy") is None:
        pytest.fail("MAVProxy is not installed: pip install --no-deps MAVProxy==1.8.75 "
                    "(pyproject.toml, the signing extra, says why --no-deps)")
    key_path = tmp_path / "sd" / "mavlink" / ".secret"
    key_path.parent.mkdir(parents=True)
    write_key_file(key_path, key_from_passphrase(PASSPHRASE), signing_timestamp_now())
    mavsdk_port = free_udp_port()
    routers: list[SigningRouter] = []
    sent = {"foreign": 0}

    def start_router(mock, _ctl) -> None:
        # The mock streams to its api_port: the router's master port.
        routers.append(SigningRouter(tmp_path / "router", PASSPHRASE, mock.api_port,
                                     mavsdk_port).start())

    def foreign(mock, ctl, marks) -> None:
        wait_offboard(ctl)
        marks["offboard"] = ctl.status()["time_s"]
        conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{mock.ready['mavlink_port']}",
                                          source_system=255, source_component=190)
        rtl_main, rtl_sub = PX4_MODES["RTL"]
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            conn.mav.command_long_send(1, 1, M.MAV_CMD_DO_SET_MODE, 0, 1 | 128, rtl_main,
                                       rtl_sub, 0, 0, 0, 0)
            conn.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196,
                                       0, 0, 0, 0, 0)
            sent["foreign"] += 2
            time.sleep(0.1)
        conn.close()

    def via_router(cfg):
        return replace(cfg, link=LinkConfig(url=f"udpin://127.0.0.1:{mavsdk_port}",
                                            autopilot_sysid=1))

    try:
        f = fly(tmp_path, pursuit, seed=3, before=start_router, fault=foreign, tweak=via_router,
                mock_extra=["--signing-key", str(key_path)])
        router_alive = routers[0].proc is not None and routers[0].proc.poll() is None
    finally:
        for r in routers:
            r.stop()
    assert router_alive
    assert f.code == daemon.EXIT_OK and f.daemon.exit_reason == "done"
    assert len(f.daemon.gates_passed) == 2
    assert f.setpoints and all(sp["sysid"] == 1 for sp in f.setpoints)
    assert_setpoints_safe(f.setpoints)
    assert all(m["to"] not in ("RTL", "LAND") for m in f.modes_after(f.marks["offboard"])
               if m["t_s"] < f.marks["offboard"] + 2.5)
    assert f.truth["final"]["armed"] and f.truth["final"]["mode"] == "HOLD"  # not disarmed
    counters = f.truth["final"]["counters"]
    # Every unsigned message was a foreign command: the router signed all of ours.
    assert sent["foreign"] >= 20
    assert counters["signature_rejected"] == sent["foreign"]


@pytest.mark.parametrize("mock_keyed", [True, False])
def test_router_passes_up_only_signed_packets(tmp_path: Path, mock_keyed: bool) -> None:
    """Downlink: with ``allow_unsigned 0`` the router forwards the autopilot's packets to
    MAVSDK only when they are signed with the key (an unkeyed autopilot is not heard)."""
    from sitl.mock_px4 import MockConfig, MockPX4

    key_path = None
    if mock_keyed:
        key_path = tmp_path / "secret"
        write_key_file(key_path, key_from_passphrase(PASSPHRASE), signing_timestamp_now())
    master_port, out_port = free_udp_port(), free_udp_port()
    mock = MockPX4(MockConfig(api_port=master_port, signing_key_path=key_path)).start()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{out_port}")
    try:
        with SigningRouter(tmp_path / "router", PASSPHRASE, master_port, out_port):
            hb = listener.recv_match(type="HEARTBEAT", blocking=True, timeout=8.0)
    finally:
        listener.close()
        mock.stop()
    assert (hb is not None) == mock_keyed
