"""Fuzzing every input the daemon parses from outside: camera frame datagrams, detection
datagrams (and the JPEG inside a frame), course files, config files, parameter files, the model
manifest. No crash (only the documented typed error), bounded memory, each bad datagram counted
by the daemon. Example counts are modest for CI; ``tests/benchmarks/fuzz_inputs.py --n 100000``
is the long run."""

from __future__ import annotations

import asyncio
import random
import resource
import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from onboard import daemon
from onboard.config import CameraConfig, load_config
from onboard.wire import WireError, parse_detection_datagram, parse_frame_datagram

from ._fuzz_inputs import FileTargets, Target, datagram_targets, valid_detection, valid_frame

DATAGRAMS = {t.name: t for t in datagram_targets()}
FILES = {t.name: t for t in FileTargets().targets()}
FAST = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


def _typed_or_accepted(t: Target, x: object) -> None:
    try:
        t.run(x)
    except t.errors as e:
        assert str(e), f"{t.name}: an error without a message"
    # anything else propagates: Hypothesis reports it as the crash it is


@pytest.mark.parametrize("name", sorted(DATAGRAMS))
@FAST
@given(seed=st.integers(0, 2**32 - 1))
def test_fuzz_datagram_parsers_mutated(name: str, seed: int) -> None:
    t = DATAGRAMS[name]
    _typed_or_accepted(t, t.make(random.Random(seed)))


@FAST
@given(data=st.binary(max_size=70_000))
def test_fuzz_datagram_parsers_raw_bytes(data: bytes) -> None:
    for t in DATAGRAMS.values():
        _typed_or_accepted(t, data)


@pytest.mark.parametrize("name", sorted(FILES))
@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1))
def test_fuzz_files(name: str, seed: int) -> None:
    t = FILES[name]
    _typed_or_accepted(t, t.make(random.Random(seed)))


def test_fuzz_seeds_are_accepted() -> None:
    """The control: unmutated seeds parse (the rejections above are for the mutations)."""
    rng = random.Random(0)
    for _ in range(20):
        parse_detection_datagram(valid_detection(rng), 2)
        parse_frame_datagram(valid_frame(rng))
    ft = FileTargets()
    for t in ft.targets():
        seed = {"course file": ft.course_seed, "config file": ft.config_seed,
                "params file": ft.params_seed, "model manifest": ft.manifest_seed}[t.name]
        t.run(seed)


def _daemon_for_detections() -> daemon.Daemon:
    cfg = load_config(None)
    cfg = replace(cfg, camera=CameraConfig(source="udp-detections", port=5600))
    d = daemon.Daemon(cfg)
    d.load()
    now = time.monotonic()
    for k in range(10):  # a pose history, so good detections are placed in the world
        d.telemetry.poses.add(now - 0.5 + 0.05 * k, np.array([0.0, 0.0, -2.5]), np.zeros(3), 0.0)
    return d


def test_fuzz_daemon_counts_every_bad_datagram() -> None:
    """Through the daemon's own handler: every datagram is either a frame or counted bad (by
    reason); the pending measurements stay bounded by the number of gates; memory is flat."""
    d = _daemon_for_detections()
    intake = d.intake
    assert intake is not None
    rng = random.Random(21)
    t = DATAGRAMS["detection datagram"]
    loop = asyncio.new_event_loop()
    n = 5000
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n_bad = 0
    try:
        for _ in range(n):
            x = t.make(rng)
            try:
                parse_detection_datagram(x, 2)
            except WireError:
                n_bad += 1
            loop.run_until_complete(intake.handle_datagram(x, time.monotonic()))
            assert len(intake.pending) <= len(intake.course.gates)
    finally:
        loop.close()
        d.executor.shutdown(wait=False)
    c = d.counters
    assert c.frames + c.bad_datagrams == n
    assert c.bad_datagrams == n_bad > 0 and c.frames > 0
    assert sum(c.bad_by_reason.values()) == c.bad_datagrams
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0
    assert grown_kib < 20 * 1024


def test_datagrams_left_when_the_camera_stops_are_counted_unparsed() -> None:
    """The flight ends while one frame is being decoded and a newer one waits: neither is a
    frame nor bad, and both are counted, so received = frames + bad + superseded + unparsed.
    (A full run once ended with one datagram in none of the first three.)"""
    import socket
    import threading

    from onboard.demo import free_udp_port

    cfg = load_config(None)
    port = free_udp_port()
    cfg = replace(cfg, camera=CameraConfig(source="udp-frames", bind="127.0.0.1", port=port))
    d = daemon.Daemon(cfg)
    d.load()
    decoding, release = threading.Event(), threading.Event()

    def slow_detect(_jpeg: bytes) -> list:
        decoding.set()
        release.wait(5.0)
        return []

    assert d.intake is not None
    d.intake.detect_jpeg = slow_detect  # type: ignore[method-assign]

    async def scenario() -> None:
        task = asyncio.create_task(d.intake.run())
        rng = random.Random(3)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            await asyncio.sleep(0.05)  # bound
            s.sendto(valid_frame(rng), ("127.0.0.1", port))
            while not decoding.is_set():
                await asyncio.sleep(0.005)
            s.sendto(valid_frame(rng), ("127.0.0.1", port))
            while d.counters.datagrams_received < 2:
                await asyncio.sleep(0.005)
        task.cancel()
        release.set()
        with pytest.raises(asyncio.CancelledError):
            await task

    try:
        asyncio.run(scenario())
    finally:
        release.set()
        d.executor.shutdown(wait=True)
    c = d.counters
    assert (c.datagrams_received, c.frames, c.bad_datagrams, c.datagrams_superseded) == (2, 0, 0, 0)
    assert c.datagrams_unparsed == 2
