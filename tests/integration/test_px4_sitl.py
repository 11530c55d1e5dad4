"""scripts/px4_sitl.sh and scripts/px4_ground_truth.py.

The ``px4`` test flies a real PX4 SITL (SIH) and runs only with ``PX4_DIR`` set to a PX4 checkout
built with ``make px4_sitl_sih``. The others need no PX4: the script's argument handling, and
the ground truth on synthetic trajectories and datagrams (``record`` on free ports, not 14550).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from typing import Any
from pathlib import Path

import numpy as np
import pytest

from onboard import gateframe
from onboard.config import load_config
from onboard.course import load_course
from onboard.demo import free_udp_port
from sitl.world import load_sitl_course, sample_gates

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "px4_sitl.sh"
GT = REPO / "scripts" / "px4_ground_truth.py"
PX4_DIR = os.environ.get("PX4_DIR")

sys.path.insert(0, str(REPO / "scripts"))
import px4_ground_truth  # noqa: E402


def _script(args: list[str], env_extra: dict[str, str] | None = None,
            timeout_s: float = 30) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PX4_DIR"}
    env["PYTHON"] = sys.executable
    env.update(env_extra or {})
    return subprocess.run(["bash", str(SCRIPT), *args], cwd=REPO, env=env, text=True,
                          capture_output=True, timeout=timeout_s)


# --- the script's arguments -----------------------------------------------------------------
def test_script_needs_px4_dir() -> None:
    r = _script(["--flights", "1"])
    assert r.returncode != 0
    assert "PX4_DIR" in r.stderr and "make px4_sitl_sih" in r.stderr


def test_script_refuses_an_unbuilt_checkout(tmp_path: Path) -> None:
    r = _script(["--flights", "1"], {"PX4_DIR": str(tmp_path)})
    assert r.returncode == 2
    assert "build it first" in r.stderr


@pytest.mark.parametrize("args", [["--flights", "0"], ["--flights", "x"], ["--seed", "-1"],
                                  ["--bogus"]])
def test_script_refuses_bad_arguments(args: list[str], tmp_path: Path) -> None:
    r = _script(args, {"PX4_DIR": str(tmp_path)})
    assert r.returncode == 2, r.stderr


@pytest.mark.parametrize("args, says", [
    (["--course", "no_such_course"], "--course 'no_such_course'"),
    (["--course", "slalom", "--model", "no/such/model.onnx"], "no such file"),
    # the daemon's own --check rule: a contract v1 model cannot fly v2 geometry
    (["--course", "slalom", "--model", "onboard/data/policy.onnx"], "needs contract v2 geometry"),
])
def test_script_refuses_a_bad_course_or_model(args: list[str], says: str, tmp_path: Path) -> None:
    r = _script(["--flights", "1", "--out", str(tmp_path / "out"), *args],
                {"PX4_DIR": str(tmp_path)}, timeout_s=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert says in r.stderr
    assert not (tmp_path / "out").exists()  # refused before anything ran


def test_course_picks_what_the_demo_picks() -> None:
    data = REPO / "onboard" / "data"
    assert px4_ground_truth.resolve_course("thesis", None) == (None, data / "policy.onnx")
    assert px4_ground_truth.resolve_course("slalom", None) == (
        data / "courses" / "slalom.toml", data / "policy_v2.onnx")
    mine = data / "pursuit_v2.onnx"
    assert px4_ground_truth.resolve_course(str(data / "courses" / "loop.toml"), mine) == (
        data / "courses" / "loop.toml", mine)


def test_config_carries_the_course_and_the_model(tmp_path: Path) -> None:
    course, model = px4_ground_truth.resolve_course("slalom", None)
    px4_ground_truth.write_config(tmp_path / "flight.toml", 6001, tmp_path / "log", course, model)
    cfg = load_config(tmp_path / "flight.toml")
    assert cfg.course_file == course and cfg.resolved_model_path() == model
    assert cfg.camera.port == 6001 and cfg.log_dir == tmp_path / "log"
    px4_ground_truth.write_config(tmp_path / "default.toml", 6001, tmp_path / "log")
    default = load_config(tmp_path / "default.toml")  # the default: unchanged
    assert default.course_file is None
    assert default.resolved_model_path() == REPO / "onboard" / "data" / "policy.onnx"


# --- ground truth on a synthetic trajectory -------------------------------------------------
def _line_through(seed: int, t0_s: float, offset2_m: tuple[float, float], x_end_m: float,
                  speed_m_s: float = 3.0, rate_hz: float = 50.0) -> tuple[np.ndarray, list[float]]:
    """Fly north at constant speed; (y, z) = gate 1's centre at its crossing time, then gate 2's
    plus ``offset2_m``. Returns the (n, 4) trajectory and the two crossing times."""
    course = load_course(None)
    gates = sample_gates(course, np.random.default_rng(seed), 1)
    t_start = t0_s + 1.0
    xs = [g.x_m for g in course.gates]
    t_cross = [t_start + x / speed_m_s for x in xs]
    c1 = gates.centres_m(t_cross[0] - t0_s)[0, 0]
    c2 = gates.centres_m(t_cross[1] - t0_s)[0, 1] + np.array([0.0, *offset2_m])
    rows = []
    for t in np.arange(t_start - 2.0, t_start + x_end_m / speed_m_s, 1.0 / rate_hz):
        x = max(0.0, (t - t_start) * speed_m_s)
        y, z = (c1 if x < (xs[0] + xs[1]) / 2 else c2)[1:]
        rows.append((t, x, y, z if t >= t_start else 0.0))
    return np.array(rows), t_cross


def test_analyse_finds_a_pass_and_a_miss_with_their_distances() -> None:
    t0 = 5000.0
    traj, t_cross = _line_through(seed=3, t0_s=t0, offset2_m=(1.0, 0.0), x_end_m=20.0)
    out = px4_ground_truth.analyse(traj, t0, seed=3)
    g1, g2 = out["gates_result"]
    assert g1["result"] == "pass" and g1["miss_m"] < 1e-3 and g1["reached"]
    assert abs(g1["t_s"] - t_cross[0]) < 1e-6
    # 1.0 m beside the centre: outside the 1.5 m opening's half side, outside the reach radius
    assert g2["result"] == "miss" and abs(g2["miss_m"] - 1.0) < 1e-3 and not g2["reached"]


def test_analyse_uses_the_renderers_gates_and_clock() -> None:
    t0 = 5000.0
    traj, _ = _line_through(seed=3, t0_s=t0, offset2_m=(0.0, 0.0), x_end_m=20.0)
    assert all(g["result"] == "pass" for g in px4_ground_truth.analyse(traj, t0, 3)["gates_result"])
    # the same path judged against other gates (seed) or another swing origin is not the same
    other_seed = px4_ground_truth.analyse(traj, t0, 4)["gates_result"]
    shifted = px4_ground_truth.analyse(traj, t0 + 2.0, 3)["gates_result"]
    assert other_seed[0]["miss_m"] > 0.05 and shifted[0]["miss_m"] > 0.05


def test_analyse_reports_a_gate_never_crossed() -> None:
    traj, _ = _line_through(seed=1, t0_s=100.0, offset2_m=(0.0, 0.0), x_end_m=12.0)
    g1, g2 = px4_ground_truth.analyse(traj, 100.0, 1)["gates_result"]
    assert g1["result"] == "pass"
    assert g2 == {"gate": 2, "result": "not reached", "miss_m": None}


def test_analyse_measures_how_far_the_vehicle_left_the_world_box() -> None:
    inside, _ = _line_through(seed=1, t0_s=100.0, offset2_m=(0.0, 0.0), x_end_m=19.9)
    beyond, _ = _line_through(seed=1, t0_s=100.0, offset2_m=(0.0, 0.0), x_end_m=21.5)
    assert px4_ground_truth.analyse(inside, 100.0, 1)["world_box_excess_m"] == 0.0
    # the course's world box ends at x = 20 m; the last sample is within a step of 21.5 m
    assert 1.4 < px4_ground_truth.analyse(beyond, 100.0, 1)["world_box_excess_m"] <= 1.5


def test_analyse_cli_and_table(tmp_path: Path) -> None:
    traj, _ = _line_through(seed=2, t0_s=50.0, offset2_m=(0.0, 1.2), x_end_m=20.0)
    csv_path = tmp_path / "trajectory.csv"
    with open(csv_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(px4_ground_truth.TRAJECTORY_FIELDS)
        w.writerows((*r, 0, 0, 0, 0) for r in traj)
    (tmp_path / "camera_ready.json").write_text(json.dumps({"t0_monotonic_s": 50.0}))
    r = subprocess.run([sys.executable, str(GT), "analyse", "--trajectory", str(csv_path),
                        "--camera-ready", str(tmp_path / "camera_ready.json"), "--seed", "2",
                        "--daemon-exit", "0", "--out", str(tmp_path / "gt.json")],
                       cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "gate 1: pass" in r.stdout and "gate 2: miss 1.2" in r.stdout
    t = subprocess.run([sys.executable, str(GT), "table", str(tmp_path / "gt.json")],
                       capture_output=True, text=True, timeout=60)
    assert t.returncode == 0, t.stderr
    assert "| 1 | 2 | 0 | pass | 0.000 | miss | 1.200 | 0.00 |" in t.stdout
    assert "both gates passed: 0/1" in t.stdout


def _through_slalom(offsets_m: dict[int, tuple[float, float]], rate_hz: float = 50.0,
                    speed_m_s: float = 2.0) -> np.ndarray:
    """Through every slalom gate along its own normal (1.5 m before to 1.5 m past), shifted in
    the gate's face by ``offsets_m[gate]`` = (right, down); hops between gates far from any."""
    course = load_sitl_course("slalom")
    rows, t = [], 100.0
    for gi, g in enumerate(course.gates):
        R = gateframe.rotation(g.heading_rad, g.tilt_rad)
        right, down = offsets_m.get(gi, (0.0, 0.0))
        for a in np.arange(-1.5, 1.5, speed_m_s / rate_hz):
            centre = np.array(course.nominal_centre_m(gi))
            rows.append((t, *gateframe.to_world(np.array([a, right, down]), centre, R)))
            t += 1.0 / rate_hz
        t += 1.0  # no sample between: the hop to the next gate's approach is one step
    return np.array(rows)


def test_analyse_judges_slalom_gates_along_their_normals() -> None:
    # 45 degree gates: along the normal through the centre passes every gate; 1.0 m to the
    # right in gate 2's face (heading -45: that is north-east in the world) misses it by 1.0 m
    out = px4_ground_truth.analyse(_through_slalom({1: (1.0, 0.0), 3: (0.3, 0.2)}), 0.0, seed=1,
                                   course_path="slalom")
    r = out["gates_result"]
    assert [g["result"] for g in r] == ["pass", "miss", "pass", "pass", "pass"], r
    assert all(r[k]["miss_m"] < 1e-6 and r[k]["reached"] for k in (0, 2, 4))
    assert abs(r[1]["miss_m"] - 1.0) < 1e-6 and not r[1]["reached"]
    # 0.36 m off the centre: within the 0.4 m reach radius (miss_m is rounded to the mm)
    assert abs(r[3]["miss_m"] - np.hypot(0.3, 0.2)) < 6e-4 and r[3]["reached"]
    # due north 0.5 m east of gate 1's centre: its +45 degree plane (x - 8) + y = 0 is crossed
    # at (7.5, 0.5), 0.707 m from the centre in its face (a north-facing plane would say 0.5 m)
    north = np.array([(100.0 + k / 50, 6.0 + k * 0.04, 0.5, -2.5) for k in range(100)])
    g1 = px4_ground_truth.analyse(north, 0.0, 1, "slalom")["gates_result"][0]
    assert g1["result"] == "pass" and abs(g1["miss_m"] - np.hypot(0.5, 0.5)) < 6e-4


def test_table_counts_the_reach_radius_and_reports_yaw(tmp_path: Path) -> None:
    out = px4_ground_truth.analyse(_through_slalom({3: (0.5, 0.0)}), 0.0, 1, "slalom")
    out["daemon_exit"] = 0
    out["yaw"] = {"err_deg_p50": 2.0, "err_deg_max": 9.5, "lag_s": 0.25}
    (tmp_path / "gt.json").write_text(json.dumps(out))
    t = px4_ground_truth.table([tmp_path / "gt.json"])
    assert "all 5 gates passed: 1/1 flights" in t  # 0.5 m off: inside the 1.5 m opening
    assert "within the reach radius: 4/5" in t
    assert "flight 1: |err| p50 2.0 max 9.5 deg, lag 0.25 s" in t


def _flight_log(path: Path, lag_ticks: int, n: int = 200, dt_s: float = 0.05) -> None:
    """A flight.jsonl whose yaw setpoint ramps at 90 deg/s to 45 deg and back, the vehicle's
    yaw following ``lag_ticks`` ticks late; a few non-offboard ticks that must not count."""
    sp_deg = np.clip(np.concatenate([np.arange(n // 2) * 4.5, (n // 2 - np.arange(n // 2)) * 4.5]),
                     0.0, 45.0) - 20.0
    lines = [json.dumps({"kind": "header"})]
    for k in range(n):
        yaw = np.radians(sp_deg[max(k - lag_ticks, 0)])
        lines.append(json.dumps({"kind": "tick", "t": 10.0 + k * dt_s, "mode": "OFFBOARD",
                                 "sent": True, "yaw": float(yaw), "yaw_sp": float(sp_deg[k])}))
    lines.append(json.dumps({"kind": "tick", "t": 99.0, "mode": "HOLD", "sent": False,
                             "yaw": 3.0, "yaw_sp": -170.0}))
    path.mkdir()
    (path / "flight.jsonl").write_text("\n".join(lines) + "\n{\"kind\": \"ti")  # a torn line


def test_yaw_tracking_measures_the_error_and_the_lag(tmp_path: Path) -> None:
    _flight_log(tmp_path / "late", lag_ticks=4)
    y = px4_ground_truth.yaw_tracking(tmp_path / "late")
    assert y is not None and y["ticks"] == 200
    assert y["lag_s"] == pytest.approx(0.2)
    assert y["err_deg_max"] == pytest.approx(18.0) and y["err_deg_max_at_lag"] < 1e-6
    assert y["sp_rate_deg_s_max"] == pytest.approx(90.0) and y["sp_range_deg"] == [-20.0, 25.0]
    _flight_log(tmp_path / "exact", lag_ticks=0)
    assert px4_ground_truth.yaw_tracking(tmp_path / "exact")["err_deg_max"] < 1e-6
    assert px4_ground_truth.yaw_tracking(tmp_path / "absent") is None


# --- record: forwards every datagram, keeps PX4's LOCAL_POSITION_NED -------------------------
def test_record_forwards_and_keeps_only_the_autopilots_position(tmp_path: Path) -> None:
    from pymavlink.dialects.v20 import common as mavlink2

    port, fwd_port = free_udp_port(), free_udp_port()
    fwd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fwd.bind(("127.0.0.1", fwd_port))
    fwd.settimeout(5.0)
    out = tmp_path / "trajectory.csv"
    proc = subprocess.Popen([sys.executable, str(GT), "record", "--port", str(port), "--forward",
                             f"127.0.0.1:{fwd_port}", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        px4 = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        stranger = mavlink2.MAVLink(None, srcSystem=2, srcComponent=1)
        msgs = [px4.local_position_ned_encode(1000, 1.5, -0.25, -2.5, 0.5, 0.0, 0.0).pack(px4),
                stranger.local_position_ned_encode(1000, 9.0, 9.0, -9.0, 0, 0, 0).pack(stranger),
                px4.attitude_encode(1000, 0, 0, 0.3, 0, 0, 0).pack(px4)]
        deadline = time.monotonic() + 20
        got: list[bytes] = []
        while not got and time.monotonic() < deadline:  # until record has bound its port
            tx.sendto(msgs[0], ("127.0.0.1", port))
            try:
                got.append(fwd.recvfrom(65536)[0])
            except TimeoutError:
                continue
        for m in msgs[1:]:
            tx.sendto(m, ("127.0.0.1", port))
            got.append(fwd.recvfrom(65536)[0])
        assert got[0] == msgs[0] and got[1:] == msgs[1:]
    finally:
        proc.send_signal(signal.SIGTERM)
        _, stderr = proc.communicate(timeout=10)
        fwd.close()
    assert proc.returncode == 0, stderr
    rows = list(csv.DictReader(out.open()))
    assert rows and {(float(r["x_m"]), float(r["y_m"]), float(r["z_m"])) for r in rows} == {
        (1.5, -0.25, -2.5)}
    assert all(abs(float(r["t_s"]) - time.monotonic()) < 60 for r in rows)  # host monotonic


def test_record_refuses_a_non_loopback_forward(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, str(GT), "record", "--port", str(free_udp_port()),
                        "--forward", "10.0.0.1:14551", "--out", str(tmp_path / "t.csv")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "not a loopback address" in r.stderr


# --- the real thing ---------------------------------------------------------------------------
def real_px4(test: Any) -> Any:
    """The marks of a test that flies a real PX4 SITL: run only with ``PX4_DIR`` set."""
    marks = (pytest.mark.px4, pytest.mark.integration, pytest.mark.slow,
             pytest.mark.skipif(not PX4_DIR, reason="PX4_DIR is not set: point it at a PX4 "
                                "checkout built with `make px4_sitl_sih` to fly a real PX4 SITL"))
    for mark in marks:
        test = mark(test)
    return test


@real_px4
def test_one_flight_through_a_real_px4_sitl(tmp_path: Path) -> None:
    r = _script(["--flights", "1", "--out", str(tmp_path)], {"PX4_DIR": str(PX4_DIR)},
                timeout_s=480)
    assert r.returncode == 0, r.stdout + r.stderr
    gt = json.loads((tmp_path / "flight_01" / "ground_truth.json").read_text())
    assert gt["daemon_exit"] == 0
    assert gt["samples"] > 500  # LOCAL_POSITION_NED at ~50 Hz for the whole flight
    assert [g["result"] for g in gt["gates_result"]] == ["pass", "pass"], gt["gates_result"]
    assert "both gates passed: 1/1" in r.stdout


@real_px4
def test_one_slalom_flight_through_a_real_px4_sitl(tmp_path: Path) -> None:
    """Contract v2 on real PX4: policy_v2.onnx, gates at +-45 degrees, yaw by the face-the-target
    rule; every gate passed within the course's reach radius."""
    r = _script(["--course", "slalom", "--flights", "1", "--out", str(tmp_path)],
                {"PX4_DIR": str(PX4_DIR)}, timeout_s=480)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "policy_v2.onnx" in r.stdout
    gt = json.loads((tmp_path / "flight_01" / "ground_truth.json").read_text())
    assert gt["daemon_exit"] == 0
    assert [g["result"] for g in gt["gates_result"]] == ["pass"] * 5, gt["gates_result"]
    assert all(g["reached"] for g in gt["gates_result"]), gt["gates_result"]
    assert gt["yaw"] is not None and gt["yaw"]["sp_range_deg"][1] - gt["yaw"]["sp_range_deg"][0] > 30
    assert "all 5 gates passed: 1/1" in r.stdout
