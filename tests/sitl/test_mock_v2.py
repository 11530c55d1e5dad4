"""The mock on a v2 course, end to end: ``kfrl-sitl --course <name|path>``, and a pymavlink client
flying offboard through slalom gate 0 (heading 45 deg) along its normal, yawed to face it: the
ground truth records the pass along the gate's normal and the telemetry the yaw."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.course import load_bundled_course
from onboard.gateframe import normal
from sitl.control import MockControl
from tests.sitl.conftest import REPO, InProcessMock, mock_process
from tests.sitl.test_mock_mavlink import Client, _set_mode_params

pytestmark = pytest.mark.integration

M = mavlink
#: LOCAL_NED velocity and yaw (position, acceleration and yaw rate ignored)
VEL_YAW_MASK = 0b1000_1100_0111
SLALOM = load_bundled_course("slalom", v2_geometry=True)


@pytest.fixture(scope="module")
def slalom_mock() -> Iterator[InProcessMock]:
    m = InProcessMock(course_path="slalom", static_gates=True)
    try:
        yield m
    finally:
        m.close()


def _send(client: Client, v_m_s: np.ndarray, yaw_rad: float, duration_s: float) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < duration_s:
        client.send(client.tx.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_YAW_MASK, 0, 0, 0, *v_m_s, 0, 0, 0, yaw_rad, 0))
        time.sleep(0.05)


def test_offboard_through_an_oriented_gate_along_its_normal(slalom_mock):
    g0 = SLALOM.gates[0]
    n = normal(g0.heading_rad)
    centre = np.array(g0.pivot_m)
    mock = slalom_mock
    mock.ctl.reset(position_m=(centre - 4.0 * n).tolist(), hovering=True)
    client = Client(mock.api_port, mock.mock.mavlink_port)
    try:
        _send(client, np.zeros(3), g0.heading_rad, 0.3)
        ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        # Turn to face the gate (PX4's yaw rate loop overshoots a 45 deg turn: about 4 s to
        # settle within 0.01 rad), then go.
        _send(client, np.zeros(3), g0.heading_rad, 4.5)
        t_go = time.monotonic()
        assert mock.ctl.status()["yaw_rad"] == pytest.approx(g0.heading_rad, abs=0.01)
        _send(client, 2.0 * n, g0.heading_rad, 4.0)
        gt = mock.ctl.ground_truth()
    finally:
        client.close()
    passes = [p for p in gt["gate_passes"] if p["t_s"] > t_go]
    assert passes and passes[0]["gate_index"] == 0
    p = passes[0]
    assert (p["outcome"], p["direction"], p["reached"], p["inside_opening"]) == \
        ("passed", 1, True, True)
    # Straight along the normal through the centre: the offset is the flight's small drift.
    assert abs(p["offset_m"][0]) < 1e-9 and math.hypot(*p["offset_m"][1:]) < 0.15
    assert gt["next_gate"] == 1 and not [c for c in gt["collisions"] if c["t_s"] > t_go]
    assert gt["gates"][0]["heading_rad"] == pytest.approx(g0.heading_rad)


def test_cli_takes_a_bundled_name_or_a_path(tmp_path):
    out = tmp_path / "out"
    with mock_process(tmp_path, "--course", "loop", "--out", str(out)) as (proc, ready):
        with MockControl(ready["control_port"]) as ctl:
            ctl.shutdown()
        proc.wait(10)
        assert proc.returncode == 0
    summary = json.loads((out / "summary.json").read_text())
    loop = load_bundled_course("loop", v2_geometry=True)
    assert summary["course"] == loop.name and len(summary["gates"]) == 6
    assert [g["heading_rad"] for g in summary["gates"]] == pytest.approx(
        [g.heading_rad for g in loop.gates])
    # A path with any gate pose loads too (no v1-only refusal); a missing one is refused.
    src = REPO / "onboard" / "data" / "courses" / "slalom.toml"
    mine = tmp_path / "mine.toml"
    mine.write_text(src.read_text())
    out2 = tmp_path / "out2"
    second = tmp_path / "second"  # its own ready file
    second.mkdir()
    with mock_process(second, "--course", str(mine), "--out", str(out2)) as (proc, ready):
        with MockControl(ready["control_port"]) as ctl:
            ctl.shutdown()
        proc.wait(10)
    assert len(json.loads((out2 / "summary.json").read_text())["gates"]) == 5
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "--course", str(tmp_path / "nope.toml"),
                        "--duration-s", "1"], cwd=REPO, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "nope.toml" in r.stderr


def test_a_pursuit_flies_the_whole_slalom_and_the_ground_truth_follows(slalom_mock):
    """pymavlink flies all five slalom gates (headings +-45 deg) with a carrot on each gate's
    normal line, yawed to each gate's heading: five passes in order, the target advancing to the
    end, no collision. (The pursuit knows the true gates: this checks the mock, not a policy.)"""
    mock = slalom_mock
    mock.ctl.reset(position_m=list(SLALOM.start.fixed_m), hovering=True)
    client = Client(mock.api_port, mock.mock.mavlink_port)
    centres = np.array([g.pivot_m for g in SLALOM.gates])
    normals = [normal(g.heading_rad) for g in SLALOM.gates]
    try:
        _send(client, np.zeros(3), 0.0, 0.3)
        ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
        assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
        t_go = time.monotonic()
        k, deadline = 0, t_go + 45.0
        while k < len(SLALOM.gates) and time.monotonic() < deadline:
            p = np.array(mock.ctl.status()["position_m"])
            along = float((p - centres[k]) @ normals[k])  # < 0 in front of gate k
            if along > 0.3:
                k += 1
                continue
            carrot = centres[k] + normals[k] * (along + 2.0)  # 2 m ahead on the normal line
            v = carrot - p
            _send(client, 2.0 * v / np.linalg.norm(v), SLALOM.gates[k].heading_rad, 0.05)
        _send(client, np.zeros(3), SLALOM.gates[-1].heading_rad, 0.5)
        gt = mock.ctl.ground_truth()
    finally:
        client.close()
    assert k == len(SLALOM.gates), f"reached gate {k} only"
    passes = [p for p in gt["gate_passes"] if p["t_s"] > t_go and p["direction"] > 0]
    assert [p["gate_index"] for p in passes] == [0, 1, 2, 3, 4]
    assert all(p["outcome"] == "passed" and p["inside_opening"] for p in passes)
    assert gt["next_gate"] is None
    assert not [c for c in gt["collisions"] if c["t_s"] > t_go]
