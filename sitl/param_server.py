"""The mock's parameter protocol, as PX4 serves it.

- PARAM_VALUE carries INT32 values bytewise in the float field (PX4's encoding,
  ``sitl.params.encode_value``); ``param_count`` and ``param_index`` follow the file's order.
- PARAM_REQUEST_READ by an unknown name, or an index past the end, gets no reply (the client
  times out), as on PX4.
- PARAM_SET for an unknown name, with a type that differs from the stored one, or with an
  out-of-range value gets no reply either (PX4 refuses it silently); an accepted set is
  answered with the new PARAM_VALUE.
- A change runs ``on_change`` (the speed and acceleration limits follow the parameters).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl import params as px

log = logging.getLogger(__name__)


def _param_id(msg: Any) -> str:
    raw = msg.param_id
    return raw.rstrip("\x00") if isinstance(raw, str) else raw.decode(errors="replace").rstrip("\x00")


class ParamServer:
    """The live parameters (loaded from ``path``) and the protocol around them."""

    def __init__(self, path: Path, encoder: mavlink.MAVLink) -> None:
        self.path = path
        self.encoder = encoder
        self.boot = px.load_params(path)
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
    def on_request_read(self, msg: Any) -> list[Any]:
        if msg.param_index >= 0:
            names = list(self.params)
            if msg.param_index >= len(names):
                return []
            name = names[msg.param_index]
        else:
            name = _param_id(msg)
            if name not in self.params:
                return []
        return [self.value_msg(name)]

    def on_request_list(self, _msg: Any) -> list[Any]:
        return [self.value_msg(name) for name in self.params]

    def on_set(self, msg: Any) -> list[Any]:
        name = _param_id(msg)
        stored = self.params.get(name)
        if stored is None:
            log.info("PARAM_SET %s: unknown parameter, no reply", name)
            return []
        if msg.param_type != stored[1]:
            log.info("PARAM_SET %s: type %d != stored %d, refused", name, msg.param_type, stored[1])
            return []
        try:
            value = px.check_value(name, px.decode_value(msg.param_value, stored[1]), stored[1])
        except px.ParamsError as e:
            log.info("PARAM_SET refused: %s", e)
            return []
        self.params[name] = (value, stored[1])
        self.on_change(self.values())
        return [self.value_msg(name)]
