"""The mock's parameter protocol, as PX4 serves it.

- The parameters are the file's, in its order, then the PX4 parameters the mock reads that
  the file does not set, at PX4's defaults (``sitl.params.PX4_DEFAULTS``).
- PARAM_VALUE carries INT32 values bytewise in the float field (PX4's encoding,
  ``sitl.params.encode_value``); ``param_count`` and ``param_index`` follow that order.
- Errors as PX4's ``src/modules/mavlink/mavlink_parameters.cpp`` answers them, with a
  PARAM_ERROR to the sender: PARAM_REQUEST_READ of an unknown name or index past the end
  (DOES_NOT_EXIST), PARAM_SET of an unknown name (DOES_NOT_EXIST), of a type other than INT32 or
  REAL32 (TYPE_UNSUPPORTED), or of a type that differs from the stored one (TYPE_MISMATCH);
  never a PARAM_VALUE. PX4 only serves requests whose target system is its own (not 0).
- A set PX4 would store but the mock cannot (a non-finite REAL32) is refused without a reply.
- An accepted set is answered with the new PARAM_VALUE, and runs ``on_change`` (the speed and
  acceleration limits follow the parameters).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl import params as px

M = mavlink

# MAV_PARAM_ERROR values newer than pymavlink 2.4.50's common dialect (PX4's mavlink submodule,
# message_definitions/v1.0/common.xml).
PARAM_ERROR_DOES_NOT_EXIST = 1
PARAM_ERROR_TYPE_UNSUPPORTED = 6
PARAM_ERROR_TYPE_MISMATCH = 7

log = logging.getLogger(__name__)


def _param_id(msg: Any) -> str:
    raw = msg.param_id
    return raw.rstrip("\x00") if isinstance(raw, str) else raw.decode(errors="replace").rstrip("\x00")


class ParamServer:
    """The live parameters (loaded from ``path``) and the protocol around them."""

    def __init__(self, path: Path, encoder: mavlink.MAVLink, sysid: int = 1) -> None:
        self.path = path
        self.encoder = encoder
        self.sysid = sysid
        self.boot = px.with_px4_defaults(px.load_params(path))
        self.params: dict[str, px.ParamValue] = dict(self.boot)
        self.on_change: Callable[[dict[str, float]], None] = lambda _values: None

    def get(self, name: str, default: float = 0.0) -> float:
        v = self.params.get(name)
        return float(v[0]) if v is not None else default

    def values(self) -> dict[str, float]:
        return px.values(self.params)

    def restore_boot(self) -> None:
        self.params = dict(self.boot)

    def value_msg(self, name: str) -> Any:
        value, ptype = self.params[name]
        index = list(self.params).index(name)
        return self.encoder.param_value_encode(name.encode(), px.encode_value(value, ptype), ptype,
                                               len(self.params), index)

    def set_checked(self, name: str, value: float) -> float:
        """The control port's set: raises ValueError (ParamsError) naming a bad name or value."""
        stored = self.params.get(name)
        if stored is None:
            raise ValueError(f"name: unknown parameter {name!r}")
        self.params[name] = (px.check_value(name, value, stored[1]), stored[1])
        self.on_change(self.values())
        return self.params[name][0]

    # --- MAVLink requests: each returns the replies -------------------------------------
    def for_us(self, msg: Any) -> bool:
        """PX4: target_system exactly ours, target_component ours or all."""
        return msg.target_system == self.sysid and msg.target_component in (0, 1)

    def _error(self, msg: Any, error: int, name: str = "", index: int = -1) -> Any:
        return self.encoder.param_error_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                               name.encode(), index, error)

    def on_request_read(self, msg: Any) -> list[Any]:
        if msg.param_index >= 0:
            names = list(self.params)
            if msg.param_index >= len(names):
                return [self._error(msg, PARAM_ERROR_DOES_NOT_EXIST,
                                    index=msg.param_index)]
            name = names[msg.param_index]
        else:
            name = _param_id(msg)
            if name not in self.params:
                return [self._error(msg, PARAM_ERROR_DOES_NOT_EXIST, name)]
        return [self.value_msg(name)]

    def on_request_list(self, _msg: Any) -> list[Any]:
        return [self.value_msg(name) for name in self.params]

    def on_set(self, msg: Any) -> list[Any]:
        name = _param_id(msg)
        stored = self.params.get(name)
        if stored is None:
            log.info("PARAM_SET %s: unknown parameter", name)
            return [self._error(msg, PARAM_ERROR_DOES_NOT_EXIST, name)]
        if msg.param_type not in px.PARAM_TYPES:
            return [self._error(msg, PARAM_ERROR_TYPE_UNSUPPORTED, name)]
        if msg.param_type != stored[1]:
            log.info("PARAM_SET %s: type %d != stored %d, refused", name, msg.param_type, stored[1])
            return [self._error(msg, PARAM_ERROR_TYPE_MISMATCH, name)]
        try:
            value = px.check_value(name, px.decode_value(msg.param_value, stored[1]), stored[1])
        except px.ParamsError as e:
            log.info("PARAM_SET refused: %s", e)
            return []
        self.params[name] = (value, stored[1])
        self.on_change(self.values())
        return [self.value_msg(name)]
