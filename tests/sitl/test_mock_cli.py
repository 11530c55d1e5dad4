"""The ``kfrl-sitl`` process: ready file, control port, camera stream and its faults, clean
shutdown with the ground truth written; plus the params file and the gate-pass recorder."""

from __future__ import annotations

import csv
import json
import math
import socket
import struct
import time

import numpy as np
import pytest

from onboard.contract import V_MAX_M_S
from onboard.course import load_course
from sitl.control import ControlError, MockControl
from sitl.ground_truth import GroundTruth
from sitl.params import (
    PARAM_TYPE_INT32,
    PARAM_TYPE_REAL32,
    ParamsError,
    decode_value,
    default_params_path,
    encode_value,
    load_params,
    parse_params,
)
from sitl.world import sample_gates
from tests.sitl.conftest import free_udp_port, mock_process

HEADER = struct.Struct("<4sBBHIdI")


# --- params ---------------------------------------------------------------------------------


def test_kfrl_params_file_is_qgc_format_and_consistent_with_the_contract():
    text = default_params_path().read_text()
    assert "# Vehicle-Id\tComponent-Id\tName\tValue\tType" in text
    p = load_params()
    assert p["COM_OF_LOSS_T"] == (0.5, PARAM_TYPE_REAL32)
    assert p["COM_OBL_RC_ACT"] == (5, PARAM_TYPE_INT32)
    for name in ("MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP"):
        assert p[name][0] >= V_MAX_M_S, name
    for name in ("GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST", "COM_RC_IN_MODE",
                 "NAV_DLL_ACT", "COM_ARM_WO_GPS", "MIS_TAKEOFF_ALT", "MPC_ACC_HOR"):
        assert name in p


def test_params_parser_errors_name_the_line_and_field():
    with pytest.raises(ParamsError, match=r"x:2: .*5 fields"):
        parse_params("# header\n1\t1\tFOO\t1\n", "x")
    with pytest.raises(ParamsError, match="FOO: INT32 parameter needs an integer"):
        parse_params("1\t1\tFOO\t1.5\t6\n")
    with pytest.raises(ParamsError, match="type 3"):
        parse_params("1\t1\tFOO\t1\t3\n")
    with pytest.raises(ParamsError, match="duplicate"):
        parse_params("1\t1\tFOO\t1\t6\n1\t1\tFOO\t2\t6\n")
    with pytest.raises(ParamsError, match="cannot read"):
        load_params("/nonexistent/x.params")


@pytest.mark.parametrize("value", [0, 1, 5, -1, 2**31 - 1, -(2**31)])
def test_int32_travels_bytewise_in_the_float_field(value):
    wire = encode_value(value, PARAM_TYPE_INT32)
    assert struct.pack("<f", wire) == struct.pack("<i", value)
    assert decode_value(wire, PARAM_TYPE_INT32) == value
    assert decode_value(encode_value(0.25, PARAM_TYPE_REAL32), PARAM_TYPE_REAL32) == 0.25


# --- ground truth ---------------------------------------------------------------------------


def test_gate_pass_records_miss_distance_and_opening():
    course = load_course()
    gates = sample_gates(course, np.random.default_rng(3), 1, dynamic=False)
    gt = GroundTruth(course, gates, t0_monotonic_s=100.0)
    centre = gates.centres_m(0.0)[0, 0]
    # Through gate 0 at 0.3 m to the side of its centre, then past gate 1 2 m off.
    off = np.array([0.0, 0.3, 0.0])
    gt.step(100.0, centre + off - np.array([0.05, 0, 0]), flying=True)
    gt.step(100.01, centre + off + np.array([0.05, 0, 0]), flying=True)
    c1 = gates.centres_m(0.0)[0, 1]
    gt.step(101.0, c1 + np.array([-0.1, 2.0, 0.0]), flying=True)
    gt.step(101.01, c1 + np.array([0.1, 2.0, 0.0]), flying=True)
    p0, p1 = gt.gate_passes
    assert (p0.gate_index, p0.direction) == (0, 1)
    assert p0.miss_m == pytest.approx(0.3, abs=1e-9) and p0.reached and p0.inside_opening
    assert p1.miss_m == pytest.approx(2.0, abs=1e-9) and not p1.reached
    assert not p1.inside_opening
    assert p0.t_s == pytest.approx(100.005)
    # Gate 1, the target after gate 0's pass, crossed 2 m off: a collision (issue 12: crossing
    # off centre is a collision); leaving the world box is one too, recorded once per exit.
    assert (p0.outcome, p1.outcome) == ("passed", "off_centre")
    gt.step(102.0, np.array([30.0, 0.0, -2.0]), flying=True)
    gt.step(102.01, np.array([30.1, 0.0, -2.0]), flying=True)
    assert [c["kind"] for c in gt.collisions] == ["gate_off_centre", "world_box"]
    assert gt.collisions[0]["gate_index"] == 1
    assert gt.collisions[0]["miss_m"] == pytest.approx(2.0, abs=1e-9)


# --- the process ----------------------------------------------------------------------------


@pytest.mark.integration
def test_cli_process_control_camera_faults_and_ground_truth(tmp_path):
    cam_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam_sock.bind(("127.0.0.1", 0))
    cam_sock.settimeout(0.1)
    cam_port = cam_sock.getsockname()[1]
    out = tmp_path / "out"
    with mock_process(tmp_path, "--camera", "detections", "--camera-port", str(cam_port),
                      "--out", str(out), "--static-gates") as (proc, ready):
        assert ready["pid"] == proc.pid and ready["camera_port"] == cam_port
        with MockControl(ready["control_port"]) as ctl:
            ctl.reset(position_m=[0.0, 0.0, -2.0], hovering=True)
            st = ctl.status()
            assert st["armed"] and st["mode"] == "HOLD"
            assert st["mavlink_port"] == ready["mavlink_port"]
            with pytest.raises(ControlError, match="unknown command"):
                ctl.call("fly_to_the_moon")
            with pytest.raises(ControlError, match="mode must be one of"):
                ctl.set_mode("SPORT")
            with pytest.raises(ControlError, match="unknown parameter"):
                ctl.set_param("NOPE", 1)
            good = _datagrams(cam_sock, 1.0)
            assert len(good) == pytest.approx(20, abs=4)  # 20 Hz
            assert all(d[:4] == b"KFRD" and _valid(d) for d in good)
            # Both gates are straight ahead in view: centre ~8 m away along the optical axis.
            n_det = struct.unpack_from("<H", good[-1], HEADER.size)[0]
            assert n_det >= 1
            ctl.camera_blackout(True)
            _datagrams(cam_sock, 0.15)
            assert _datagrams(cam_sock, 0.5) == []
            ctl.camera_blackout(False)
            ctl.camera_garble(True)
            _datagrams(cam_sock, 0.15)
            garbled = _datagrams(cam_sock, 0.5)
            assert garbled and not all(_valid(d) for d in garbled)
            ctl.camera_garble(False)
            ctl.shutdown()
        proc.wait(10)
        assert proc.returncode == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["course"] == "thesis-two-gates"
    assert any(e["kind"] == "reset" for e in summary["events"])
    with open(out / "trajectory.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) > 50 and math.isclose(float(rows[-1]["z_m"]), -2.0, abs_tol=0.1)
    assert (out / "setpoints.csv").read_text().startswith("t_s,type_mask")


def _datagrams(sock: socket.socket, duration_s: float) -> list[bytes]:
    out = []
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        try:
            out.append(sock.recv(70_000))
        except TimeoutError:
            pass
    return out


def _valid(d: bytes) -> bool:
    """Header sane and the payload length and the count agree with the datagram."""
    if len(d) < HEADER.size + 4:
        return False
    magic, version, _f, _r, _fid, t, length = HEADER.unpack_from(d)
    if magic != b"KFRD" or version != 1 or length != len(d) - HEADER.size:
        return False
    n = struct.unpack_from("<H", d, HEADER.size)[0]
    return length == 4 + 20 * n and math.isfinite(t)


@pytest.mark.integration
def test_cli_sigterm_stops_cleanly_and_bad_options_fail(tmp_path):
    with mock_process(tmp_path, "--out", str(tmp_path / "o")) as (proc, _ready):
        time.sleep(0.3)
        proc.terminate()
        proc.wait(10)
        assert proc.returncode == 0
    assert (tmp_path / "o" / "summary.json").exists()
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "sitl.cli", "--api-port", "0"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "api_port" in r.stderr
    assert free_udp_port() > 0


@pytest.mark.integration
def test_camera_only_renders_from_another_autopilots_pose(tmp_path):
    """--camera-only listens to an autopilot's telemetry (here the mock's GCS stream stands in
    for a real PX4) and streams the gates from that pose."""
    import os
    import subprocess
    import sys

    from tests.sitl.conftest import REPO, stop_process, wait_ready_file

    gcs_port = free_udp_port()
    cam_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam_sock.bind(("127.0.0.1", 0))
    cam_sock.settimeout(0.1)
    ready = tmp_path / "cam_ready.json"
    cam = subprocess.Popen(
        [sys.executable, "-m", "sitl.cli", "--camera-only", "--listen",
         f"udpin:127.0.0.1:{gcs_port}", "--camera", "detections", "--camera-port",
         str(cam_sock.getsockname()[1]), "--ready-file", str(ready), "--static-gates"],
        cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL)
    try:
        wait_ready_file(ready, cam)
        assert _datagrams(cam_sock, 0.5) == []  # no pose yet: nothing to render from
        with mock_process(tmp_path, "--gcs-port", str(gcs_port)) as (_proc, info), \
                MockControl(info["control_port"]) as ctl:
            ctl.reset(position_m=[0.0, 0.0, -2.0], hovering=True)
            _datagrams(cam_sock, 1.0)
            got = _datagrams(cam_sock, 1.0)
            assert len(got) == pytest.approx(20, abs=5) and all(_valid(d) for d in got)
            assert any(struct.unpack_from("<H", d, HEADER.size)[0] >= 1 for d in got)
    finally:
        stop_process(cam)
        cam_sock.close()
