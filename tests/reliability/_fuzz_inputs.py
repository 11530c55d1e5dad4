"""Generators and targets for fuzzing every input the daemon parses from outside (shared by
tests/reliability/test_fuzz.py and tests/benchmarks/fuzz_inputs.py).

A target takes one generated input and either accepts it or raises its documented typed error
(``WireError``, ``CourseError``, ``ConfigError``, ``ParamsError``, ``PolicyError``); anything
else is a crash. Inputs are valid seeds mutated at the byte level (flips, truncation, splices,
random header fields) or replaced by random bytes, so both the deep checks and the framing are
exercised.
"""

from __future__ import annotations

import math
import random
import re
import struct
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from onboard import params as params_mod
from onboard.config import ConfigError, load_config
from onboard.course import CourseError, load_course
from onboard.policy import OnnxPolicy, PolicyError, manifest_path_for
from onboard.wire import (
    DET_COUNT,
    DET_ITEM,
    DETECTION_MAGIC,
    FRAME_MAGIC,
    HEADER,
    WireError,
    decode_jpeg,
    parse_detection_datagram,
    parse_frame_datagram,
)

N_GATES = 2
_DATA = resources.files("onboard.data")


def _jpeg(w: int, h: int, seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (h, w), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 60])
    assert ok
    return buf.tobytes()


_JPEGS = [_jpeg(32, 24, 1), _jpeg(64, 48, 2), _jpeg(160, 120, 3)]


def _header(magic: bytes, payload: bytes) -> bytes:
    return HEADER.pack(magic, 1, 0, 0, 7, time.monotonic(), len(payload)) + payload


def valid_detection(rng: random.Random) -> bytes:
    n = rng.randrange(0, N_GATES + 1)
    gates = rng.sample(range(N_GATES), n)
    parts = [DET_COUNT.pack(n, 0)]
    for g in gates:
        flags = rng.choice((0, 1))
        parts.append(DET_ITEM.pack(g, flags, 0, rng.uniform(-5, 5), rng.uniform(-5, 5),
                                   rng.uniform(0.5, 30), rng.uniform(0.01, 1.0) if flags else 0.0))
    return _header(DETECTION_MAGIC, b"".join(parts))


def valid_frame(rng: random.Random) -> bytes:
    return _header(FRAME_MAGIC, rng.choice(_JPEGS))


_SPECIAL_F64 = (math.nan, math.inf, -math.inf, -1.0, 0.0, 1e300, -0.0, 5e-324)
_SPECIAL_F32 = struct.pack("<f", math.nan), struct.pack("<f", math.inf), struct.pack("<f", 3e38)


def mutate(rng: random.Random, data: bytes, max_len: int = 70_000) -> bytes:
    """One to four byte-level mutations of ``data``."""
    b = bytearray(data)
    for _ in range(rng.randrange(1, 5)):
        op = rng.randrange(9)
        if op == 0 and b:  # flip bits
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1 and b:  # truncate
            del b[rng.randrange(len(b)):]
        elif op == 2:  # append junk
            b += rng.randbytes(rng.randrange(1, 64))
        elif op == 3 and b:  # overwrite a run with random bytes
            i = rng.randrange(len(b))
            n = rng.randrange(1, 16)
            b[i:i + n] = rng.randbytes(n)
        elif op == 4 and len(b) >= 24:  # a random header field (version .. length)
            field = rng.choice(((4, "B"), (5, "B"), (6, "H"), (8, "I"), (12, "d"), (20, "I")))
            off, fmt = field
            val = (rng.choice(_SPECIAL_F64) if fmt == "d" else
                   rng.choice((0, 1, 2, 0xFF, 0xFFFF, 0xFFFFFFFF) if fmt == "I" else (0, 1, 2, 255)))
            if fmt == "H":
                val = int(val) & 0xFFFF
            elif fmt == "B":
                val = int(val) & 0xFF
            struct.pack_into("<" + fmt, b, off, val)
        elif op == 5 and len(b) >= 4:  # a special float32 anywhere (4-aligned)
            i = rng.randrange(0, len(b) - 3)
            b[i:i + 4] = rng.choice(_SPECIAL_F32)
        elif op == 6 and b:  # duplicate a slice
            i = rng.randrange(len(b))
            b[i:i] = b[i:i + rng.randrange(1, 256)]
        elif op == 7:  # insert a random byte
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
        elif op == 8 and b:  # delete a byte
            del b[rng.randrange(len(b))]
    return bytes(b[:max_len])


def _bytes_input(rng: random.Random, valid: Callable[[random.Random], bytes]) -> bytes:
    r = rng.random()
    if r < 0.1:
        return valid(rng)
    if r < 0.2:
        return rng.randbytes(rng.choice((0, 1, 23, 24, 25, 100, 65_507, 65_600)))
    return mutate(rng, valid(rng))


def _text_input(rng: random.Random, seed: bytes) -> bytes:
    r = rng.random()
    if r < 0.05:
        return seed
    if r < 0.1:
        return rng.randbytes(rng.randrange(0, 4000))
    if r < 0.55:  # a value swapped for another (keeps the TOML mostly valid: deep checks)
        text = seed.decode()
        nums = list(re.finditer(r"(?<![\w.])-?\d+(\.\d+)?(e-?\d+)?", text))
        if nums:
            m = rng.choice(nums)
            new = rng.choice(("nan", "inf", "-inf", "-1", "0", "1e308", "99999999999", "1.5",
                              '"x"', "true", "[]", "-0.0", "1e-320"))
            text = text[:m.start()] + new + text[m.end():]
        return text.encode()
    return mutate(rng, seed, max_len=70_000)


@dataclass
class Target:
    name: str
    make: Callable[[random.Random], object]
    run: Callable[[object], object]
    errors: tuple[type[BaseException], ...]

    def reason(self, e: BaseException) -> str:
        """A short, bounded label: the wire reason, or the field (or first words) the error
        names after its file path."""
        if isinstance(e, WireError):
            return e.reason
        parts = [q for q in str(e).split(": ") if "/" not in q and not q.startswith("<")]
        if not parts:
            return type(e).__name__
        head = parts[0]
        if re.fullmatch(r"[A-Za-z_][\w.\[\]]*", head) and len(head) < 40 and len(parts) > 1:
            return head  # a field name (config/course) or a parameter name
        if head.startswith(("not valid TOML", "not UTF-8")):
            return head.split(" (")[0][:24]
        return " ".join(head.split()[:3])[:28]


class FileTargets:
    """Targets that read files (course, config, params, manifest) through one scratch dir."""

    def __init__(self, model: Path | None = None) -> None:
        self.dir = Path(tempfile.mkdtemp(prefix="kfrl-fuzz-"))
        self.course_seed = _DATA.joinpath("default_course.toml").read_bytes()
        self.config_seed = _DATA.joinpath("flight.toml").read_bytes()
        self.params_seed = params_mod.default_params_path().read_bytes()
        self.model = model or Path(str(_DATA.joinpath("pursuit.onnx")))
        self.manifest_seed = manifest_path_for(self.model).read_bytes()

    def _write(self, name: str, data: bytes) -> Path:
        p = self.dir / name
        p.write_bytes(data)
        return p

    def targets(self) -> list[Target]:
        return [
            Target("course file", lambda r: _text_input(r, self.course_seed),
                   lambda d: load_course(self._write("course.toml", d)), (CourseError,)),
            Target("config file", lambda r: _text_input(r, self.config_seed),
                   lambda d: load_config(self._write("flight.toml", d)), (ConfigError,)),
            Target("params file", lambda r: _text_input(r, self.params_seed),
                   lambda d: params_mod.load_params(self._write("kfrl.params", d)),
                   (params_mod.ParamsError,)),
            Target("model manifest", lambda r: _text_input(r, self.manifest_seed),
                   lambda d: OnnxPolicy(self.model, manifest=self._write("m.json", d)),
                   (PolicyError,)),
        ]


def datagram_targets() -> list[Target]:
    return [
        Target("detection datagram", lambda r: _bytes_input(r, valid_detection),
               lambda d: parse_detection_datagram(d, N_GATES), (WireError,)),
        Target("frame datagram", lambda r: _bytes_input(r, valid_frame),
               parse_frame_datagram, (WireError,)),
        Target("jpeg payload", lambda r: _bytes_input(r, lambda q: q.choice(_JPEGS)),
               decode_jpeg, (WireError,)),
    ]
