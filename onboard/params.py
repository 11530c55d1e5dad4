"""Expected vehicle parameters (``firmware_params/kfrl.params``) and the check against a vehicle.

File format: QGroundControl's ``.params`` (``# Vehicle-Id Component-Id Name Value Type`` header,
tab- or space-separated rows, type 6 = INT32, 9 = REAL32; QGC writes some INT32 values as
"5.000000", read as the integer). This is the one parser: the mock (``sitl/params.py``) reads the
same files through it and adds the MAVLink wire encoding.

Comparison. MAVSDK hands INT32 parameters back as Python ints and REAL32 as floats that went
through float32, so a REAL32 is compared with a relative tolerance of float32 round-off (a
file value of 0.7 comes back as 0.699999988). A parameter the vehicle does not have is a
difference too ("found" = None).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from onboard.textio import read_bounded_text

PARAM_TYPE_INT32 = 6
PARAM_TYPE_REAL32 = 9
INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1
REAL32_MAX = 3.4028234663852886e38  # the largest finite float32
MAX_PARAMS_FILE_BYTES = 256 * 1024
MAX_PARAM_NAME_CHARS = 16
# float32 has a 24-bit mantissa: 2**-23 ~ 1.2e-7 relative; allow a little more.
_REL_TOL = 1e-6


class ParamsError(ValueError):
    """A ``.params`` file breaks the format; the message names the file and line."""


@dataclass(frozen=True)
class ExpectedParam:
    name: str
    value: float | int
    param_type: int  # PARAM_TYPE_INT32 or PARAM_TYPE_REAL32


@dataclass(frozen=True)
class ParamDifference:
    name: str
    expected: float | int
    found: float | int | None  # None: the vehicle does not have it

    def __str__(self) -> str:
        found = "missing" if self.found is None else repr(self.found)
        return f"{self.name}: expected {self.expected!r}, found {found}"


def default_params_path() -> Path:
    """``firmware_params/kfrl.params`` of the source tree this package lives in."""
    return Path(__file__).resolve().parent.parent / "firmware_params" / "kfrl.params"


def parse_params(text: str, source: str = "<memory>") -> dict[str, ExpectedParam]:
    """Parameters of a ``.params`` text, in file order. Errors name ``source:line``."""
    out: dict[str, ExpectedParam] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        param = _parse_line(line, f"{source}:{lineno}")
        if param.name in out:
            raise ParamsError(f"{source}:{lineno}: {param.name}: duplicate parameter, listed twice")
        out[param.name] = param
    return out


def _parse_line(line: str, where: str) -> ExpectedParam:
    cols = line.split()
    if len(cols) != 5:
        raise ParamsError(f"{where}: expected 5 columns (5 fields: Vehicle-Id Component-Id Name "
                          f"Value Type), got {len(cols)}")
    _, _, name, value_s, type_s = cols
    if not name.isascii() or len(name) > MAX_PARAM_NAME_CHARS:
        raise ParamsError(f"{where}: name {name!r}: must be ASCII, at most 16 characters")
    try:
        ptype = int(type_s)
    except ValueError:
        raise ParamsError(f"{where}: {name}: type {type_s!r} is not an integer") from None
    if ptype not in (PARAM_TYPE_INT32, PARAM_TYPE_REAL32):
        raise ParamsError(f"{where}: {name}: type {ptype} not one of 6 (INT32), 9 (REAL32)")
    value = _number(value_s, ptype, f"{where}: {name}")
    # The vehicle stores INT32 / float32: a value outside their range is not a value it can
    # hold, so comparing against it would report a difference that no setting could fix.
    if not math.isfinite(value) or (
            ptype == PARAM_TYPE_INT32 and not INT32_MIN <= value <= INT32_MAX) or (
            ptype == PARAM_TYPE_REAL32 and abs(value) > REAL32_MAX):
        raise ParamsError(f"{where}: {name}: value {value_s!r} does not fit type {ptype}")
    return ExpectedParam(name, value, ptype)


def _number(value_s: str, ptype: int, where: str) -> float | int:
    """The file's number as the type's Python type. QGroundControl writes some INT32 values as
    an integral float ("5.000000"): that is the integer."""
    try:
        return int(value_s) if ptype == PARAM_TYPE_INT32 else float(value_s)
    except ValueError:
        pass
    try:
        f = float(value_s)
    except ValueError:
        raise ParamsError(f"{where}: value {value_s!r} is not a number") from None
    if ptype == PARAM_TYPE_INT32 and f.is_integer():
        return int(f)
    if ptype == PARAM_TYPE_INT32 and math.isfinite(f):
        raise ParamsError(f"{where}: INT32 parameter needs an integer, value {value_s!r} does "
                          f"not fit type 6")
    return f  # nan / inf: refused by the range check with the value as written


def load_params(path: str | Path | None = None) -> dict[str, ExpectedParam]:
    p = default_params_path() if path is None else Path(path)
    text = read_bounded_text(p, MAX_PARAMS_FILE_BYTES, "parameter file", ParamsError)
    return parse_params(text, str(p))


def _same(expected: ExpectedParam, found: float | int) -> bool:
    if expected.param_type == PARAM_TYPE_INT32:
        return isinstance(found, int) and not isinstance(found, bool) and found == expected.value
    f = float(found)
    e = float(expected.value)
    return math.isfinite(f) and math.isclose(f, e, rel_tol=_REL_TOL, abs_tol=1e-9)


def compare(
    expected: Mapping[str, ExpectedParam], found: Mapping[str, float | int]
) -> list[ParamDifference]:
    """Every expected parameter whose vehicle value differs (or is missing), in file order."""
    diffs = []
    for name, exp in expected.items():
        if name not in found:
            diffs.append(ParamDifference(name, exp.value, None))
        elif not _same(exp, found[name]):
            diffs.append(ParamDifference(name, exp.value, found[name]))
    return diffs


@dataclass(frozen=True)
class VelocityLimits:
    """The speed limits the safety layer clamps below (PX4 would clamp anyway, but silently)."""

    xy_m_s: float
    up_m_s: float
    down_m_s: float
    acc_hor_m_s2: float


def velocity_limits(params: Mapping[str, ExpectedParam]) -> VelocityLimits:
    def get(name: str, default: float) -> float:
        p = params.get(name)
        return default if p is None else float(p.value)

    # Defaults are PX4's own, for a params file that omits them.
    return VelocityLimits(
        xy_m_s=get("MPC_XY_VEL_MAX", 12.0),
        up_m_s=get("MPC_Z_VEL_MAX_UP", 3.0),
        down_m_s=get("MPC_Z_VEL_MAX_DN", 1.5),
        acc_hor_m_s2=get("MPC_ACC_HOR", 3.0),
    )
