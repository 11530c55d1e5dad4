"""PX4 parameter files (QGroundControl ``.params`` format) and the MAVLink parameter encoding.

File format (what QGroundControl's Parameters > Tools > Save to file writes)::

    # Vehicle-Id Component-Id Name Value Type
    1	1	COM_OF_LOSS_T	0.500000000000000000	9

tab separated (runs of spaces are tolerated), ``#`` starts a comment line, type 6 = INT32 and
9 = REAL32 (``MAV_PARAM_TYPE``). Other types are refused: PX4 only uses these two.

Wire quirk (PX4 and MAVSDK rely on it): an INT32 parameter travels *bytewise* inside the float
``param_value`` field of PARAM_VALUE / PARAM_SET, i.e. ``struct.pack('<i', v)`` reinterpreted as
``<f``; it is not converted to a float number. ``encode_value`` / ``decode_value`` do that.

The onboard daemon has its own parser on purpose (``onboard`` imports nothing from ``sitl``).
"""

from __future__ import annotations

import math
import struct
from pathlib import Path

PARAM_TYPE_INT32 = 6
PARAM_TYPE_REAL32 = 9
PARAM_TYPES = (PARAM_TYPE_INT32, PARAM_TYPE_REAL32)
MAX_PARAM_NAME_CHARS = 16  # MAVLink's param_id field
MAX_PARAMS_FILE_BYTES = 1024 * 1024
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1

ParamValue = tuple[float | int, int]


class ParamsError(ValueError):
    """A ``.params`` file or a value breaks the format; the message names the line or field."""


def default_params_path() -> Path:
    """``firmware_params/kfrl.params`` of the source tree this package lives in."""
    return Path(__file__).resolve().parent.parent / "firmware_params" / "kfrl.params"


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


def _parse_line(line: str, lineno: int, where: str) -> tuple[str, ParamValue]:
    fields = line.split("\t") if "\t" in line else line.split()
    fields = [f.strip() for f in fields if f.strip()]
    if len(fields) != 5:
        raise ParamsError(
            f"{where}:{lineno}: expected 5 fields (Vehicle-Id Component-Id Name Value Type), "
            f"got {len(fields)}"
        )
    _sys, _comp, name, raw_value, raw_type = fields
    if not name or len(name) > MAX_PARAM_NAME_CHARS or not name.isascii():
        raise ParamsError(f"{where}:{lineno}: name {name!r} must be 1..16 ASCII characters")
    try:
        param_type = int(raw_type)
    except ValueError:
        raise ParamsError(f"{where}:{lineno}: {name}: type {raw_type!r} is not an integer") from None
    try:
        number: float | int = int(raw_value) if param_type == PARAM_TYPE_INT32 else float(raw_value)
    except ValueError:
        try:  # QGC writes "5.000000" for some INT32s: accept an integral float
            number = float(raw_value)
        except ValueError:
            raise ParamsError(f"{where}:{lineno}: {name}: value {raw_value!r} is not a number") from None
    try:
        return name, (check_value(name, number, param_type), param_type)
    except ParamsError as e:
        raise ParamsError(f"{where}:{lineno}: {e}") from None


def parse_params(text: str, where: str = "<memory>") -> dict[str, ParamValue]:
    """Parameters of a ``.params`` text, in file order: name -> (value, MAV_PARAM_TYPE)."""
    out: dict[str, ParamValue] = {}
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        name, value = _parse_line(line, lineno, where)
        if name in out:
            raise ParamsError(f"{where}:{lineno}: {name}: duplicate parameter")
        out[name] = value
    return out


def load_params(path: str | Path | None = None) -> dict[str, ParamValue]:
    """Read a QGroundControl ``.params`` file (default: ``firmware_params/kfrl.params``)."""
    p = Path(path) if path is not None else default_params_path()
    try:
        size = p.stat().st_size
    except OSError as e:
        raise ParamsError(f"{p}: cannot read parameter file: {e.strerror}") from None
    if size > MAX_PARAMS_FILE_BYTES:
        raise ParamsError(f"{p}: {size} bytes, limit {MAX_PARAMS_FILE_BYTES}")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ParamsError(f"{p}: not UTF-8 text") from None
    return parse_params(text, str(p))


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
