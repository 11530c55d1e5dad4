"""F6: NaN, inf, out-of-range, malformed and outlier detections mixed into a flight's stream:
rejected by the parser (counted by reason) or by Mahalanobis gating (``gated`` in the log);
the filter state stays finite and the flight completes."""

from __future__ import annotations

import math
import random
import time
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import assert_setpoints_safe, fly, wait_offboard
from ._hostile import BAD_DETECTION_REASON, bad_detections, outlier, sender

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def test_F06_bad_detections(tmp_path: Path, model_paths) -> None:
    sent: dict[str, int] = {}

    def inject(mock, ctl, marks) -> None:
        rng = random.Random(6)
        wait_offboard(ctl)
        marks["start"] = ctl.status()["time_s"]
        with sender(mock.camera_port) as s:
            for k in range(60):  # ~3 s at ~20 Hz, between the mock's own 20 Hz detections
                if ctl.status()["mode"] != "OFFBOARD":
                    break
                # An outlier only reaches the filter if no genuine detection of the same gate
                # replaces it before the next tick ("latest value only"); every third datagram,
                # with this loop's period drifting against the 20 Hz tick, sweeps the phase so
                # some always do (one in ten sometimes lost all of them).
                if k % 3 == 1:
                    s.send(outlier(time.monotonic(), gate=0))
                    sent["outlier"] = sent.get("outlier", 0) + 1
                else:
                    name, data = rng.choice(sorted(bad_detections(rng).items()))
                    s.send(data)
                    sent[name] = sent.get(name, 0) + 1
                time.sleep(0.05)

    f = fly(tmp_path, model_paths["pursuit"], seed=3, fault=inject)
    assert f.code == daemon.EXIT_OK and f.daemon.exit_reason == "done"
    assert len(f.daemon.gates_passed) == 2
    c = f.daemon.counters
    n_bad = sum(v for k, v in sent.items() if k != "outlier")
    # Every datagram is parsed, superseded by a newer one before parsing, or still unparsed
    # when the camera stopped at the end of the flight: each counted.
    assert c.datagrams_received == (c.frames + c.bad_datagrams + c.datagrams_superseded
                                    + c.datagrams_unparsed)
    assert c.datagrams_unparsed <= 2  # at most one waiting and one mid-parse at the end
    # Every bad datagram counted, each under its own reason. (None is superseded: a detection
    # datagram is parsed on the loop thread before the next one is read, and the injection
    # ends while the flight still runs, so none is left unparsed either.)
    expected: dict[str, int] = {}
    for kind, n in sent.items():
        if kind != "outlier":
            reason = BAD_DETECTION_REASON[kind]
            expected[reason] = expected.get(reason, 0) + n
    assert len(expected) >= 5, sent  # most kinds were sent (the draw is seeded)
    assert c.bad_by_reason == expected, (c.bad_by_reason, sent)
    assert c.bad_datagrams == n_bad
    ticks = [r for r in f.records() if r.get("kind") == "tick"]
    codes = [code for r in ticks for code in r["codes"]]
    assert "gated" in codes  # the outliers were seen and refused by the filter
    assert "reinit" not in codes and "nonfinite" not in codes
    for r in ticks:  # the filter state stays finite (null = a gate never seen)
        for row in r["est"]:
            assert all(v is None for v in row) or all(math.isfinite(v) for v in row), r["est"]
    summary = f.daemon.summary(f.code)  # what summary.json reports for the flight
    assert summary["bad_by_reason"] == expected and summary["bad_datagrams"] == n_bad
    assert_setpoints_safe(f.setpoints)
