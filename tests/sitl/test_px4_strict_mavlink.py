"""The mock as strict as PX4 (issue 14, item 2) on the wire, seen by a raw pymavlink client:
PARAM_ERROR answers, PX4's defaults served, SYS_STATUS bits and no fence status, HOME_POSITION
set again at arming, the 1 Hz heartbeat across changes."""

from __future__ import annotations

import struct
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.param_server import (
    PARAM_ERROR_DOES_NOT_EXIST,
    PARAM_ERROR_TYPE_MISMATCH,
    PARAM_ERROR_TYPE_UNSUPPORTED,
)
from sitl.params import PX4_DEFAULTS, load_params
from tests.sitl.test_mock_mavlink import GCS_COMPID, GCS_SYSID, Client

pytestmark = pytest.mark.integration

M = mavlink


@pytest.fixture
def client(mock):
    c = Client(mock.api_port, mock.mock.mavlink_port)
    yield c
    c.close()


def _param_error(client, timeout_s: float = 1.0):
    return client.wait("PARAM_ERROR", timeout_s)


def test_param_set_of_an_unknown_name_is_answered_with_param_error(client, mock):
    client.recv(0.1)
    client.send(client.tx.param_set_encode(1, 1, b"NOPE_NOT_THERE", 1.0, M.MAV_PARAM_TYPE_REAL32))
    err = _param_error(client)
    assert err is not None and err.error == PARAM_ERROR_DOES_NOT_EXIST
    assert err.param_id == "NOPE_NOT_THERE"
    assert (err.target_system, err.target_component) == (GCS_SYSID, GCS_COMPID)
    assert err.get_srcSystem() == 1 and err.get_srcComponent() == 1
    # type mismatch and an unsupported type: PARAM_ERROR too, the value unchanged
    client.send(client.tx.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 4.0, M.MAV_PARAM_TYPE_REAL32))
    err = _param_error(client)
    assert err is not None and err.error == PARAM_ERROR_TYPE_MISMATCH
    client.send(client.tx.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 4.0, M.MAV_PARAM_TYPE_UINT8))
    err = _param_error(client)
    assert err is not None and err.error == PARAM_ERROR_TYPE_UNSUPPORTED
    # reading an unknown name or an index past the end
    client.send(client.tx.param_request_read_encode(1, 1, b"NOPE_NOT_THERE", -1))
    err = _param_error(client)
    assert err is not None and err.error == PARAM_ERROR_DOES_NOT_EXIST
    client.send(client.tx.param_request_read_encode(1, 1, b"", 9999))
    err = _param_error(client)
    assert err is not None and err.error == PARAM_ERROR_DOES_NOT_EXIST and err.param_index == 9999
    # PX4 serves only requests for its own system id: a broadcast (0) gets nothing at all
    client.send(client.tx.param_set_encode(0, 1, b"NOPE_NOT_THERE", 1.0, M.MAV_PARAM_TYPE_REAL32))
    assert client.wait("PARAM_ERROR", 0.4) is None and client.wait("PARAM_VALUE", 0.1) is None
    assert mock.ctl.status()["counters"]["rx_bad"] == 0


def test_the_px4_parameters_the_mock_reads_are_served_at_px4_defaults(client, mock):
    boot = load_params()
    client.send(client.tx.param_request_list_encode(1, 1))
    values = {m.param_id: m for _t, m in client.recv(0.8, {"PARAM_VALUE"})}
    expected = set(boot) | set(PX4_DEFAULTS)
    assert set(values) == expected and len(expected) > len(boot)
    assert all(m.param_count == len(expected) for m in values.values())
    # the file's order first, then PX4's defaults for what it does not set
    order = sorted(values, key=lambda n: values[n].param_index)
    assert order[:len(boot)] == list(boot)
    for name in ("COM_SPOOLUP_TIME", "MPC_TKO_RAMP_T", "MPC_Z_VEL_P_ACC", "LNDMC_Z_VEL_MAX"):
        value, ptype = PX4_DEFAULTS[name]
        m = values[name]
        assert m.param_type == ptype and m.param_value == pytest.approx(value)
    home_en = values["COM_HOME_EN"]
    assert struct.unpack("<i", struct.pack("<f", home_en.param_value))[0] == 1  # bytewise INT32
    assert values["COM_OF_LOSS_T"].param_value == pytest.approx(0.5)  # the file wins


def test_sys_status_as_px4_composes_it_and_no_fence_status(client, mock):
    msgs = client.recv(1.2, {"SYS_STATUS", "FENCE_STATUS"})
    assert not [m for _t, m in msgs if m.get_type() == "FENCE_STATUS"]  # PX4 sends none
    st = [m for _t, m in msgs if m.get_type() == "SYS_STATUS"][-1]
    present, enabled, health = (st.onboard_control_sensors_present,
                                st.onboard_control_sensors_enabled,
                                st.onboard_control_sensors_health)
    fence = M.MAV_SYS_STATUS_GEOFENCE
    assert not (present | enabled | health) & fence  # PX4 reports no geofence component
    assert present & ~health == 0  # no present component has an error
    rc = M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    assert enabled == present | rc  # enabled = present, or required but unhealthy: RC
    assert not health & rc and not present & rc
    # what real PX4 SIH sent, disarmed on the ground (docs/sitl.md)
    assert (present, enabled, health) == (0x300C02F, 0x301C02F, 0x1320C83F)
    assert health & M.MAV_SYS_STATUS_PREARM_CHECK and not present & M.MAV_SYS_STATUS_PREARM_CHECK
    # health is set for components that are not there (PX4: no error reported for them)
    diff = M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    assert health & diff and not present & diff
    # bits PX4's stream never reports
    for bit in (M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL, M.MAV_SYS_STATUS_SENSOR_YAW_POSITION,
                M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL):
        assert not (present | enabled | health) & bit


def _home(client, timeout_s: float = 3.0):
    client.send(client.tx.command_long_encode(1, 1, M.MAV_CMD_REQUEST_MESSAGE, 0,
                                              M.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0))
    return client.wait("HOME_POSITION", timeout_s)


def test_home_position_is_set_again_at_arming(client, mock):
    mock.ctl.reset(position_m=[5.0, -3.0, -0.2], hovering=True)
    home = _home(client)
    assert home is not None and (home.x, home.y, home.z) == (0.0, 0.0, 0.0)
    ack = client.command(M.MAV_CMD_NAV_LAND)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    t0 = time.monotonic()
    while mock.ctl.status()["armed"] and time.monotonic() - t0 < 6.0:
        client.recv(0.1)  # drain: a full socket buffer would drop the next ACK
    assert not mock.ctl.status()["armed"]  # landed, detected, auto-disarmed
    ack = client.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    home = _home(client)
    assert home is not None and (home.x, home.y) == pytest.approx((5.0, -3.0), abs=0.05)
    assert home.z == pytest.approx(0.0, abs=0.01)
    # latitude moved 5 m north of the boot home: 5 / 111 km
    assert home.latitude - round(mock.mock.config.home_lat_deg * 1e7) == pytest.approx(450, abs=3)
