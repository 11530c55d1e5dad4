"""MAVLink 2 message signing in the mock, as PX4 v1.18 does it; pymavlink does the HMAC.

What is emulated (docs/sitl.md, "Signing", cites the PX4 files):

- The key lives in a file, PX4's layout (``src/modules/mavlink/mavlink_sign_control.cpp`` and
  ``mavlink_signing_storage.cpp``): 32 key bytes, then the 64-bit signing timestamp
  (little-endian, 10 us ticks since 2015-01-01 UTC). A missing or short file, or an all-zero key
  with a zero timestamp, means signing is off and everything is accepted.
- With a key, every outgoing message is signed, and an incoming message that is unsigned (or
  badly signed) is dropped unless its id is on the small allowlist (``UNSIGNED_ALLOWED``). A
  dropped message is never seen by any handler: a foreign unsigned COMMAND_LONG gets no ACK.
- SETUP_SIGNING sets, replaces, or (all zeros) clears the key and writes the file; it is
  refused while armed (v1.18). With signing on it must itself be signed, like any message.
  Off, it is accepted unsigned from anyone: PX4's trust-on-first-use.

The signing timestamp is wall-clock time by the MAVLink spec (so that a rebooted peer does not
replay old timestamps); it is the one wall-clock read in the mock, and nothing is timed with it.
``key_from_passphrase`` is MAVProxy's and Mission Planner's convention (SHA-256 of the
passphrase), so one passphrase file serves the router and the key file.
"""

from __future__ import annotations

import hashlib
import logging
import os
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)

KEY_BYTES = 32
_TIMESTAMP = struct.Struct("<Q")
_EPOCH_2015_S = 1420070400
_TICKS_PER_S = 100_000

#: Unsigned messages PX4 v1.18 still accepts with a key set.
UNSIGNED_ALLOWED = frozenset({
    mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS,
    mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE, mavlink.MAVLINK_MSG_ID_COLLISION,
})


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing key PASSPHRASE`` derives (SHA-256)."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def signing_timestamp_now() -> int:
    """MAVLink's signing timestamp for now: 10 us ticks since 2015-01-01 UTC (wall clock)."""
    return int((max(time.time(), _EPOCH_2015_S) - _EPOCH_2015_S) * _TICKS_PER_S)


def read_key_file(path: Path) -> tuple[bytes, int] | None:
    """(key, timestamp) from a PX4 key file, or None when signing is off (no file, short file,
    all-zero key and timestamp)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    if len(data) < KEY_BYTES + _TIMESTAMP.size:
        return None
    key = data[:KEY_BYTES]
    (stamp,) = _TIMESTAMP.unpack_from(data, KEY_BYTES)
    if stamp == 0 and not any(key):
        return None
    return key, stamp


def write_key_file(path: Path, key: bytes, timestamp: int) -> None:
    """Write a PX4 key file atomically, readable by its owner only."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"key: must be {KEY_BYTES} bytes, got {len(key)}")
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_CREAT | os.O_WRONLY | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(key + _TIMESTAMP.pack(timestamp))
    os.replace(tmp, path)


class MockSigning:
    """Signing state of one mock: the parser ``rx`` verifies, the packer ``tx`` signs."""

    def __init__(self, key_path: Path | None, rx: Any, tx: Any,
                 counters: dict[str, int]) -> None:
        self.key_path = None if key_path is None else Path(key_path)
        self.rx, self.tx, self.counters = rx, tx, counters
        counters.setdefault("signature_rejected", 0)
        counters.setdefault("setup_signing_refused", 0)
        stored = None if self.key_path is None else read_key_file(self.key_path)
        self._apply(None if stored is None else stored[0], 0 if stored is None else stored[1])

    @property
    def enabled(self) -> bool:
        return self.rx.signing.secret_key is not None

    def _apply(self, key: bytes | None, timestamp: int) -> None:
        if key is None:
            for mav in (self.rx, self.tx):
                mav.signing.secret_key = None
                mav.signing.sign_outgoing = False
                mav.signing.allow_unsigned_callback = None
            log.info("signing: off")
            return
        # PX4 reconciles the stored timestamp with its clock: never sign or accept behind both.
        stamp = max(timestamp, signing_timestamp_now())
        self.rx.signing.secret_key = key
        self.rx.signing.sign_outgoing = False
        self.rx.signing.allow_unsigned_callback = self._allow_unsigned
        self.rx.signing.timestamp = stamp
        self.tx.signing.secret_key = key
        self.tx.signing.sign_outgoing = True
        self.tx.signing.link_id = 0
        self.tx.signing.timestamp = stamp
        log.info("signing: on (key %s...)", hashlib.sha256(key).hexdigest()[:8])

    def _allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        log.debug("signing: unsigned or badly signed message id %d", msg_id)
        return msg_id in UNSIGNED_ALLOWED

    def rejected(self, bad: Any) -> bool:
        """Whether a BAD_DATA message is the parser dropping an unsigned or badly signed one
        (counted as ``signature_rejected``)."""
        if getattr(bad, "reason", "") != "Invalid signature":
            return False
        self.counters["signature_rejected"] += 1
        return True

    def on_setup_signing(self, msg: Any, armed: bool) -> bool:
        """SETUP_SIGNING addressed to us; False if refused (armed)."""
        if armed:
            self.counters["setup_signing_refused"] += 1
            log.warning("signing: SETUP_SIGNING refused while armed")
            return False
        key = bytes(msg.secret_key)
        off = msg.initial_timestamp == 0 and not any(key)
        if self.key_path is not None:
            try:
                write_key_file(self.key_path, key, msg.initial_timestamp)
            except OSError as e:  # PX4 keeps the new key in memory when the SD card fails
                log.error("signing: cannot write %s: %s", self.key_path, e)
        self._apply(None if off else key, msg.initial_timestamp)
        return True


# ---------------------------------------------------------------------------------------------
# The companion's side: MAVProxy as the signing router (docs/safety.md says why MAVProxy)


def mavproxy_argv(master: str, out: str, sysid: int = 1, compid: int = 195) -> list[str]:
    """MAVProxy as a headless signing router: ``master`` is the autopilot's link (signed),
    ``out`` MAVSDK's loopback port (unsigned).

    MAVProxy re-packs each forwarded message to sign it (its ``mavfwd_signing``), and that
    re-pack stamps MAVProxy's own system and component ids on it: the router therefore takes
    MAVSDK's companion identity (1/195), or the autopilot would address its ACKs to the router
    and MAVSDK would time out. Its own heartbeat and stream-rate requests are off and only the
    signing module is loaded, so the router adds next to no traffic of its own.
    ``allow_unsigned 0``: MAVProxy's default accepts (and forwards to MAVSDK) unsigned or badly
    signed packets from the autopilot's side; off, only RADIO and RADIO_STATUS pass unsigned.
    """
    return [sys.executable, "-m", "MAVProxy.mavproxy", f"--master={master}", f"--out={out}",
            "--non-interactive", "--no-state", "--default-modules=signing", "--streamrate=-1",
            f"--source-system={sysid}", f"--source-component={compid}", "--mavversion=2.0",
            "--cmd=set heartbeat 0", "--cmd=set allow_unsigned 0"]


def write_router_keys(home: Path, master: str, passphrase: str) -> Path:
    """``HOME/.mavproxy/signing.keys`` (mode 600), where MAVProxy looks up the passphrase of a
    link by its device (``host:port`` matches any protocol): never on a command line. MAVProxy
    splits each line on whitespace and silently skips a line that is not two words: a
    passphrase with a space would leave the link unsigned, so it is refused here."""
    if not passphrase or any(c.isspace() for c in passphrase) or not passphrase.isascii():
        raise ValueError("passphrase: must be non-empty ASCII without whitespace (MAVProxy's "
                         "signing.keys format)")
    d = Path(home) / ".mavproxy"
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    device = master.split(":", 1)[1] if master.startswith(("udpin:", "udpout:", "udp:")) \
        else master
    path = d / "signing.keys"
    fd = os.open(path, os.O_CREAT | os.O_WRONLY | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(f"{device} {passphrase}\n")
    return path


class SigningRouter:
    """A MAVProxy process between an autopilot's UDP port and MAVSDK's (tests, benchmarks)."""

    def __init__(self, home: Path, passphrase: str, master_port: int, out_port: int,
                 host: str = "127.0.0.1") -> None:
        self.master = f"udpin:{host}:{master_port}"
        self.out = f"udpout:{host}:{out_port}"
        self.home = Path(home)
        self.keys = write_router_keys(self.home, self.master, passphrase)
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> SigningRouter:
        env = dict(os.environ, HOME=str(self.home), MAVLINK20="1")
        self.proc = subprocess.Popen(mavproxy_argv(self.master, self.out), env=env,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        return self

    def stop(self) -> None:
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.terminate()
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)

    def __enter__(self) -> SigningRouter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
