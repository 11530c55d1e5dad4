"""The daemon's configuration: one TOML file -> frozen dataclasses, every field validated.

Sections (see ``onboard/data/flight.toml`` for the documented default): ``[link]``, ``[course]``,
``[camera]``, ``[model]``, ``[limits]``, ``[failsafe]``, ``[timeouts]``, ``[plan]``, ``[log]``.
Relative input paths (course, model, params file) are resolved against the config file's
directory; an empty course or model path means the bundled one (``onboard/data``). The log
directory is an output: a relative ``[log] dir`` resolves against the working directory at load
time, whichever config (bundled, or a file anywhere, the bundled one included) gave it, so a log
never lands inside the installed package. Errors name the dotted field and the allowed values:
``ConfigError: link.url: 'udp://...' is the deprecated udpout syntax; use 'udpin://127.0.0.1:PORT'``.

Link URL quirks of MAVSDK 4 (measured, see the shared MAVSDK notes): ``udpin://:14540`` is
rejected by MAVSDK itself, and ``udp://host:port`` means *udpout* in the deprecated syntax and
discovers nothing; both are refused here with the fix in the message.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from onboard.textio import read_bounded

MAX_CONFIG_BYTES = 64 * 1024
CAMERA_SOURCES = ("udp-frames", "udp-detections", "opencv")
FINAL_ACTIONS = ("hold", "land")
_UDPIN = re.compile(r"^udpin://(?P<host>[^:/\s]+):(?P<port>\d{1,5})$")


class ConfigError(ValueError):
    """The configuration breaks the schema; the message names the field."""


def _num(where: str, v: Any, lo: float, hi: float, integer: bool = False) -> Any:
    bad_type = isinstance(v, bool) or not isinstance(v, int | float)
    if bad_type or (integer and not isinstance(v, int)):
        raise ConfigError(f"{where}: must be {'an integer' if integer else 'a number'}, got {v!r}")
    if not math.isfinite(float(v)) or not lo <= v <= hi:
        raise ConfigError(f"{where}: must be in [{lo}, {hi}], got {v!r}")
    return v


def check_link_url(url: str) -> str:
    """Accept ``udpin://HOST:PORT``, ``tcpout://HOST:PORT``, ``serial:///dev/X:BAUD``."""
    if url.startswith("udp://"):
        raise ConfigError(
            f"link.url: {url!r} is the deprecated udpout syntax and discovers nothing; "
            "use 'udpin://127.0.0.1:PORT'"
        )
    if url.startswith("udpin://"):
        m = _UDPIN.match(url)
        if m is None:
            raise ConfigError(
                f"link.url: {url!r}: MAVSDK 4 needs an explicit host, e.g. 'udpin://127.0.0.1:14540'"
            )
        if not 1 <= int(m["port"]) <= 65535:
            raise ConfigError(f"link.url: port must be in [1, 65535], got {m['port']}")
        return url
    if url.startswith(("serial://", "tcpout://", "tcpin://")):
        return url
    raise ConfigError(f"link.url: {url!r}: expected udpin://HOST:PORT, tcpout://..., or serial://...")


@dataclass(frozen=True)
class LinkConfig:
    url: str = "udpin://127.0.0.1:14540"
    autopilot_sysid: int = 1  # obey only this system (F20)
    # "off": MAVSDK (which cannot sign) talks to the autopilot's link directly, unsigned.
    # "router": a MAVLink 2 signing router (deploy/kfrl-signing-router.service) sits between
    # MAVSDK on loopback (``url``) and the autopilot; --check listens for signed traffic.
    signing: str = "off"
    signing_keys: str = ""  # the router's signing.keys, for --check (its mode, never its text)

    def __post_init__(self) -> None:
        check_link_url(self.url)
        _num("link.autopilot_sysid", self.autopilot_sysid, 1, 255, integer=True)
        if self.signing not in ("off", "router"):
            raise ConfigError(f"link.signing: must be 'off' or 'router', got {self.signing!r}")
        m = _UDPIN.match(self.url)
        if self.signing == "router" and (m is None or not m["host"].startswith("127.")):
            raise ConfigError("link.signing = 'router': link.url must be the router's loopback "
                              f"port, e.g. 'udpin://127.0.0.1:14540', got {self.url!r}")


@dataclass(frozen=True)
class CameraConfig:
    source: str = "udp-frames"
    bind: str = "127.0.0.1"  # loopback unless configured (F20)
    port: int = 5600
    device: str = "0"  # opencv: device index or URL
    latency_s: float | None = None  # None: the course's camera.latency_s
    # True: the camera is held level (a gimbal, or the mock, which renders level frames), so
    # camera -> NED uses the vehicle's yaw only; False: the full roll/pitch/yaw attitude.
    stabilised: bool = True
    # cv2.FileStorage YAML/JSON from a calibration (onboard/calibration.py); None: the course's
    # intrinsics. A relative path resolves against the config file's directory.
    calibration: Path | None = None

    def __post_init__(self) -> None:
        if self.source not in CAMERA_SOURCES:
            raise ConfigError(f"camera.source: {self.source!r} not one of {CAMERA_SOURCES}")
        if self.calibration is not None and self.source == "udp-detections":
            raise ConfigError("camera.calibration: only for the image sources (udp-frames, "
                              "opencv); udp-detections carries no image to undistort")
        _num("camera.port", self.port, 1, 65535, integer=True)
        if not self.bind:
            raise ConfigError("camera.bind: must be an address, e.g. '127.0.0.1'")
        if self.latency_s is not None:
            _num("camera.latency_s", self.latency_s, 0.0, 1.0)
        if not isinstance(self.stabilised, bool):
            raise ConfigError(f"camera.stabilised: must be true or false, got {self.stabilised!r}")


@dataclass(frozen=True)
class LimitsConfig:
    """Limits below the vehicle's parameters: the tighter of the two is applied."""

    v_max_m_s: float = 3.0  # contract.V_MAX_M_S; must match the policy's contract
    geofence_margin_m: float = 0.5  # extra margin beyond the v^2/(2a) braking distance
    brake_accel_m_s2: float = 2.0  # deceleration assumed for the braking distance
    max_nonfinite_actions: int = 3  # K non-finite policy outputs in a row -> Hold
    max_deadline_misses: int = 10  # missed control deadlines in a row -> Hold
    # F11: a tick that wakes more than late_tick_ms after its deadline is "late" (counted);
    # max_late_ticks late ticks in a row (1 s at 20 Hz) mean the loop is starved -> Hold.
    late_tick_ms: float = 10.0
    max_late_ticks: int = 20
    # A shadow tick this long before each deadline, then a spin to it (0: plain sleep): after
    # 50 ms of sleep the tick's code and the policy's weights are out of the caches, which made
    # detections -> setpoint ~3x slower; the spin also takes the ~1 ms timer granularity out of
    # the setpoint interval. Costs warm_lead_ms of CPU per tick (3 % of a core at 20 Hz).
    warm_lead_ms: float = 1.5
    # 1-99: run the control loop's thread (the event loop: tick, telemetry, camera receiver)
    # under SCHED_FIFO at this priority, so busy processes at normal priority cannot delay a
    # tick; 0 = off. Needs root or CAP_SYS_NICE (an rtprio limit); refused -> a warning and
    # normal priority. Threads started after it (MAVSDK's, the watchdog) inherit it; the
    # detection worker does not.
    realtime_priority: int = 0

    def __post_init__(self) -> None:
        _num("limits.v_max_m_s", self.v_max_m_s, 0.1, 12.0)
        _num("limits.geofence_margin_m", self.geofence_margin_m, 0.0, 10.0)
        _num("limits.brake_accel_m_s2", self.brake_accel_m_s2, 0.1, 20.0)
        _num("limits.max_nonfinite_actions", self.max_nonfinite_actions, 1, 100, integer=True)
        _num("limits.max_deadline_misses", self.max_deadline_misses, 1, 1000, integer=True)
        _num("limits.late_tick_ms", self.late_tick_ms, 0.1, 1000.0)
        _num("limits.max_late_ticks", self.max_late_ticks, 1, 10000, integer=True)
        _num("limits.warm_lead_ms", self.warm_lead_ms, 0.0, 10.0)
        _num("limits.realtime_priority", self.realtime_priority, 0, 99, integer=True)


@dataclass(frozen=True)
class FailsafeConfig:
    coast_s: float = 0.6  # fly on the tracker prediction this long without a detection (F4)
    lost_zero_s: float = 0.5  # then command zero this long before Hold (F5)
    watchdog_periods: float = 2.0  # stale control loop -> zero velocity + Hold (F3)
    # No telemetry, or no heartbeat (1 Hz), this long -> Hold attempt and exit (F1/F2). 2 s:
    # two missed heartbeats, and detection (+ a tick) stays well inside the row's 3 s.
    link_lost_s: float = 2.0

    def __post_init__(self) -> None:
        _num("failsafe.coast_s", self.coast_s, 0.0, 10.0)
        _num("failsafe.lost_zero_s", self.lost_zero_s, 0.0, 10.0)
        _num("failsafe.watchdog_periods", self.watchdog_periods, 1.0, 20.0)
        _num("failsafe.link_lost_s", self.link_lost_s, 0.5, 30.0)


@dataclass(frozen=True)
class TimeoutsConfig:
    connect_s: float = 15.0
    ready_s: float = 20.0
    params_s: float = 20.0
    track_wait_s: float = 15.0  # F7: no gate track within this -> exit non-zero, never armed
    arm_s: float = 10.0
    takeoff_s: float = 30.0
    offboard_s: float = 5.0  # per start() attempt
    mode_s: float = 10.0  # waiting for Hold/Land to show up
    flight_s: float = 120.0  # whole offboard flight

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            _num(f"timeouts.{name}", getattr(self, name), 0.1, 3600.0)


@dataclass(frozen=True)
class PlanConfig:
    takeoff_alt_m: float = 2.5
    after_last_gate: str = "hold"
    on_signal: str = "hold"
    offboard_retries: int = 3
    stop_after_gate_s: float = 1.0  # keep flying past the last gate's plane this long

    def __post_init__(self) -> None:
        _num("plan.takeoff_alt_m", self.takeoff_alt_m, 0.5, 50.0)
        if self.after_last_gate not in FINAL_ACTIONS:
            raise ConfigError(
                f"plan.after_last_gate: {self.after_last_gate!r} not one of {FINAL_ACTIONS}"
            )
        if self.on_signal not in FINAL_ACTIONS:
            raise ConfigError(f"plan.on_signal: {self.on_signal!r} not one of {FINAL_ACTIONS}")
        _num("plan.offboard_retries", self.offboard_retries, 1, 20, integer=True)
        _num("plan.stop_after_gate_s", self.stop_after_gate_s, 0.0, 10.0)


@dataclass(frozen=True)
class FlightConfig:
    link: LinkConfig = field(default_factory=LinkConfig)
    course_file: Path | None = None  # None: bundled default course
    camera: CameraConfig = field(default_factory=CameraConfig)
    model_path: Path | None = None  # None: bundled onboard/data/policy.onnx
    params_file: Path | None = None  # None: firmware_params/kfrl.params
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    timeouts: TimeoutsConfig = field(default_factory=TimeoutsConfig)
    plan: PlanConfig = field(default_factory=PlanConfig)
    log_dir: Path = Path("runs/flights")
    source: str = "<defaults>"

    def resolved_model_path(self) -> Path:
        if self.model_path is not None:
            return self.model_path
        return Path(str(resources.files("onboard.data").joinpath("policy.onnx")))


_SECTIONS: dict[str, type] = {
    "link": LinkConfig,
    "camera": CameraConfig,
    "limits": LimitsConfig,
    "failsafe": FailsafeConfig,
    "timeouts": TimeoutsConfig,
    "plan": PlanConfig,
}


def _section(name: str, table: Any) -> Any:
    cls = _SECTIONS[name]
    if not isinstance(table, dict):
        raise ConfigError(f"{name}: must be a table")
    known = set(cls.__dataclass_fields__)
    unknown = set(table) - known
    if unknown:
        raise ConfigError(f"{name}: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
    for key, value in table.items():
        default = cls.__dataclass_fields__[key].default
        if isinstance(default, str) and not isinstance(value, str):
            raise ConfigError(f"{name}.{key}: must be a string, got {value!r}")
    try:
        return cls(**table)
    except TypeError as e:
        raise ConfigError(f"{name}: {e}") from None


def _path(where: str, table: dict[str, Any], key: str, base: Path) -> Path | None:
    v = table.pop(key, "")
    if not isinstance(v, str):
        raise ConfigError(f"{where}.{key}: must be a string path, got {v!r}")
    if not v:
        return None
    p = Path(v).expanduser()
    return p if p.is_absolute() else base / p


def parse_config(data: dict[str, Any], base_dir: Path, source: str = "<memory>") -> FlightConfig:
    data = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    allowed = {*_SECTIONS, "course", "model", "log"}
    unknown = set(data) - allowed
    if unknown:
        raise ConfigError(f"unknown section(s) {sorted(unknown)}; known: {sorted(allowed)}")
    calibration = None
    if isinstance(data.get("camera"), dict) and "calibration" in data["camera"]:
        calibration = _path("camera", data["camera"], "calibration", base_dir)
    kw: dict[str, Any] = {name: _section(name, data[name]) for name in _SECTIONS if name in data}
    if calibration is not None:
        kw["camera"] = _section("camera", {**data["camera"], "calibration": calibration})
    course = data.get("course", {})
    model = data.get("model", {})
    log = data.get("log", {})
    tables = (("course", course, {"file"}), ("model", model, {"path", "params_file"}),
              ("log", log, {"dir"}))
    for name, table, keys in tables:
        if not isinstance(table, dict):
            raise ConfigError(f"{name}: must be a table")
        if set(table) - keys:
            raise ConfigError(f"{name}: unknown field(s) {sorted(set(table) - keys)}")
    kw["course_file"] = _path("course", course, "file", base_dir)
    kw["model_path"] = _path("model", model, "path", base_dir)
    kw["params_file"] = _path("model", model, "params_file", base_dir)
    log_dir = _path("log", log, "dir", Path.cwd())
    if log_dir is not None:
        kw["log_dir"] = log_dir
    return FlightConfig(**kw, source=source)


def load_config(path: str | Path | None = None) -> FlightConfig:
    """Load ``path``, or the bundled ``onboard/data/flight.toml`` for ``None``."""
    if path is None:
        text = resources.files("onboard.data").joinpath("flight.toml").read_bytes()
        source, base = "onboard/data/flight.toml", Path.cwd()
    else:
        p = Path(path)
        text = read_bounded(p, MAX_CONFIG_BYTES, "config", ConfigError)
        source, base = str(p), p.resolve().parent
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{source}: not valid TOML: {e}") from e
    try:
        return parse_config(data, base, source)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


FinalAction = Literal["hold", "land"]
