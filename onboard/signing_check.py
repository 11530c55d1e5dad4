"""``kfrl-onboard --check``'s line on link signing: what it verified, and what it did not.

MAVSDK 4.1 cannot sign, so a signed link means a signing router between MAVSDK on loopback and
the autopilot (``link.signing = "router"``, deploy/kfrl-signing-router.service). The router
forwards the autopilot's packets to MAVSDK's port unchanged, signature and all, so listening
on that port for a moment shows (MAVLink 2 header only: byte 0 is 0xFD, byte 2 the
incompatibility flags, bit 0 = signed, byte 5 the system id) whether the router is up and the
autopilot signs. It does not show that the router signs what it sends up with the autopilot's
key: no signature is checked here (the daemon has no MAVLink library of its own); a wrong key
shows as every command timing out. The router's keys file is checked for its mode only.
"""

from __future__ import annotations

import socket
import time
from pathlib import Path

from onboard.config import _UDPIN, LinkConfig

_MAVLINK2_MAGIC = 0xFD
_SIGNED_FLAG = 0x01
LISTEN_S = 1.5  # heartbeats come at 1 Hz: at least one in any 1.5 s


def _keys_note(path: str) -> str:
    if not path:
        return "link.signing_keys not set: the router's keys file was not checked"
    p = Path(path)
    try:
        mode = p.stat().st_mode & 0o777
    except OSError as e:
        return f"router keys file {p}: {e.strerror}"
    if mode & 0o077:
        return f"router keys file {p} is mode {mode:o}: readable by others, make it 600"
    return f"router keys file {p} (mode {mode:o})"


def listen(host: str, port: int, sysid: int, listen_s: float = LISTEN_S) -> tuple[int, int]:
    """(MAVLink 2 packets from ``sysid``, how many of them signed) heard on host:port."""
    heard = signed = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, port))
        s.settimeout(0.1)
        t_end = time.monotonic() + listen_s
        while time.monotonic() < t_end:
            try:
                data = s.recv(2048)
            except TimeoutError:
                continue
            if len(data) >= 10 and data[0] == _MAVLINK2_MAGIC and data[5] == sysid:
                heard += 1
                signed += bool(data[2] & _SIGNED_FLAG)
    return heard, signed


def signing_report(link: LinkConfig, listen_s: float = LISTEN_S) -> str:
    """One line (or two) for --check; never changes its exit code."""
    if link.signing == "off":
        return ("link signing: off (link.signing = \"off\"): anything that can write to the "
                "autopilot's link can command the vehicle (docs/safety.md, Signing)")
    m = _UDPIN.match(link.url)
    assert m is not None  # LinkConfig refuses a router without a loopback udpin url
    host, port = m["host"], int(m["port"])
    keys = _keys_note(link.signing_keys)
    try:
        heard, signed = listen(host, port, link.autopilot_sysid, listen_s)
    except OSError as e:
        return (f"link signing: router: cannot listen on {host}:{port} ({e.strerror}): is a "
                f"daemon running? Nothing verified; {keys}")
    where = f"{heard} MAVLink 2 packets from system {link.autopilot_sysid} on {host}:{port}"
    if heard == 0:
        return (f"link signing: router: NOTHING heard on {host}:{port} in {listen_s:.1f} s: "
                f"the router or the autopilot is down; {keys}")
    if signed < heard:
        return (f"link signing: router: NOT SIGNED: {where}, only {signed} signed: the "
                f"autopilot has no key, or something else sends to this port; {keys}")
    return (f"link signing: router: signed: {where} in {listen_s:.1f} s, all signed (the "
            f"router is up, the autopilot signs); {keys}. Not verified: that the router signs "
            "with the autopilot's key (a wrong key shows as every command timing out)")
