"""PX4 parameter files (QGroundControl ``.params`` format) and the MAVLink parameter encoding.

File format (what QGroundControl's Parameters > Tools > Save to file writes)::

    # Vehicle-Id Component-Id Name Value Type
    1	1	COM_OF_LOSS_T	0.500000000000000000	9

tab separated (runs of spaces are tolerated), ``#`` starts a comment line, type 6 = INT32 and
9 = REAL32 (``MAV_PARAM_TYPE``). Other types are refused: PX4 only uses these two.

Wire quirk (PX4 and MAVSDK rely on it): an INT32 parameter travels *bytewise* inside the float
``param_value`` field of PARAM_VALUE / PARAM_SET, i.e. ``struct.pack('<i', v)`` reinterpreted as
``<f``; it is not converted to a float number. ``encode_value`` / ``decode_value`` do that.

Parsing is ``onboard.params``' (one parser, so the mock serves exactly the values the daemon
checks against); this module adds the wire side: values rounded to what the wire carries, and
the INT32 bytewise encoding.
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

from onboard import params as onboard_params
from onboard.params import (
    INT32_MAX,
    INT32_MIN,
    MAX_PARAM_NAME_CHARS,
    MAX_PARAMS_FILE_BYTES,
    PARAM_TYPE_INT32,
    PARAM_TYPE_REAL32,
    ExpectedParam,
    ParamsError,
    default_params_path,
)

__all__ = [
    "INT32_MAX", "INT32_MIN", "MAX_PARAMS_FILE_BYTES", "MAX_PARAM_NAME_CHARS", "PARAM_TYPES",
    "PARAM_TYPE_INT32", "PARAM_TYPE_REAL32", "PX4_DEFAULTS", "ParamValue", "ParamsError",
    "check_value", "decode_value", "default_params_path", "encode_value", "load_params",
    "parse_params", "values", "with_px4_defaults",
]

PARAM_TYPES = (PARAM_TYPE_INT32, PARAM_TYPE_REAL32)

ParamValue = tuple[float | int, int]

#: The PX4 parameters the mock reads, at PX4's defaults (each one's ``*_params.yaml`` or
#: ``module.yaml`` in PX4-Autopilot: commander, land_detector, mc_pos_control, navigator,
#: geofence, mc_att_control). A ``.params`` file overrides any of them; the mock serves the rest as PX4 would.
PX4_DEFAULTS: dict[str, ParamValue] = {
    "COM_OF_LOSS_T": (1.0, PARAM_TYPE_REAL32),
    "COM_OBL_RC_ACT": (0, PARAM_TYPE_INT32),
    "COM_DISARM_LAND": (2.0, PARAM_TYPE_REAL32),
    "COM_DISARM_PRFLT": (10.0, PARAM_TYPE_REAL32),
    "COM_SPOOLUP_TIME": (1.0, PARAM_TYPE_REAL32),
    "COM_HOME_EN": (1, PARAM_TYPE_INT32),
    "MPC_XY_VEL_MAX": (12.0, PARAM_TYPE_REAL32),
    "MPC_XY_CRUISE": (5.0, PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_UP": (3.0, PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_DN": (1.5, PARAM_TYPE_REAL32),
    "MPC_Z_VEL_P_ACC": (4.0, PARAM_TYPE_REAL32),
    "MPC_ACC_HOR": (3.0, PARAM_TYPE_REAL32),
    "MPC_LAND_SPEED": (0.7, PARAM_TYPE_REAL32),
    "MPC_TKO_SPEED": (1.5, PARAM_TYPE_REAL32),
    "MPC_TKO_RAMP_T": (3.0, PARAM_TYPE_REAL32),
    "MPC_YAWRAUTO_MAX": (90.0, PARAM_TYPE_REAL32),
    "MIS_TAKEOFF_ALT": (2.5, PARAM_TYPE_REAL32),
    "RTL_RETURN_ALT": (30.0, PARAM_TYPE_REAL32),  # SIH airframe (the yaml: 60)
    "LNDMC_Z_VEL_MAX": (0.25, PARAM_TYPE_REAL32),
    "LNDMC_XY_VEL_MAX": (1.5, PARAM_TYPE_REAL32),
    "GF_ACTION": (2, PARAM_TYPE_INT32),
    "GF_MAX_HOR_DIST": (0.0, PARAM_TYPE_REAL32),
    "GF_MAX_VER_DIST": (0.0, PARAM_TYPE_REAL32),
    # mc_att_control_params.yaml: how an offboard yaw setpoint is flown (sitl.flight_model)
    "MC_YAW_P": (2.8, PARAM_TYPE_REAL32),
    "MC_YAW_WEIGHT": (0.4, PARAM_TYPE_REAL32),
    "MC_YAWRATE_MAX": (200.0, PARAM_TYPE_REAL32),
}


def check_value(name: str, value: float | int, param_type: int) -> float | int:
    """``value`` coerced to ``param_type``; raises naming the parameter if it does not fit."""
    if param_type == PARAM_TYPE_INT32:
        if isinstance(value, float) and not value.is_integer():
            raise ParamsError(f"{name}: INT32 parameter needs an integer, got {value!r}")
        iv = int(value)
        if not INT32_MIN <= iv <= INT32_MAX:
            raise ParamsError(f"{name}: {iv} outside the INT32 range")
        return iv
    if param_type == PARAM_TYPE_REAL32:
        fv = float(value)
        if not math.isfinite(fv):
            raise ParamsError(f"{name}: REAL32 parameter must be finite, got {value!r}")
        # Round through float32 so a served value equals what the wire can carry.
        return struct.unpack("<f", struct.pack("<f", fv))[0]
    raise ParamsError(f"{name}: type {param_type} not one of {PARAM_TYPES} (6 INT32, 9 REAL32)")


def _served(parsed: dict[str, ExpectedParam]) -> dict[str, ParamValue]:
    return {name: (check_value(name, p.value, p.param_type), p.param_type)
            for name, p in parsed.items()}


def parse_params(text: str, where: str = "<memory>") -> dict[str, ParamValue]:
    """Parameters of a ``.params`` text, in file order: name -> (value as the wire carries it,
    MAV_PARAM_TYPE)."""
    return _served(onboard_params.parse_params(text, where))


def load_params(path: str | Path | None = None) -> dict[str, ParamValue]:
    """Read a QGroundControl ``.params`` file (default: ``firmware_params/kfrl.params``)."""
    return _served(onboard_params.load_params(path))


def with_px4_defaults(params: dict[str, ParamValue]) -> dict[str, ParamValue]:
    """``params`` in their order, then every ``PX4_DEFAULTS`` entry they do not set."""
    out = dict(params)
    for name, (value, ptype) in PX4_DEFAULTS.items():
        out.setdefault(name, (check_value(name, value, ptype), ptype))
    return out


def values(params: dict[str, ParamValue]) -> dict[str, float]:
    """name -> value as float (what ``VehicleParams.with_limits_from_params`` takes)."""
    return {k: float(v) for k, (v, _t) in params.items()}


def encode_value(value: float | int, param_type: int) -> float:
    """The float that goes into ``param_value`` on the wire (INT32: bytewise)."""
    if param_type == PARAM_TYPE_INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_value(wire_value: float, param_type: int) -> float | int:
    """Inverse of :func:`encode_value`."""
    if param_type == PARAM_TYPE_INT32:
        return struct.unpack("<i", struct.pack("<f", wire_value))[0]
    return float(wire_value)
