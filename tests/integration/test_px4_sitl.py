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
from pathlib import Path

import numpy as np
import pytest

from onboard.course import load_course
from onboard.demo import free_udp_port
from sitl.world import sample_gates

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
@pytest.mark.px4
@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.skipif(not PX4_DIR, reason="PX4_DIR is not set: point it at a PX4 checkout built "
                                        "with `make px4_sitl_sih` to fly a real PX4 SITL")
def test_one_flight_through_a_real_px4_sitl(tmp_path: Path) -> None:
    r = _script(["--flights", "1", "--out", str(tmp_path)], {"PX4_DIR": str(PX4_DIR)},
                timeout_s=480)
    assert r.returncode == 0, r.stdout + r.stderr
    gt = json.loads((tmp_path / "flight_01" / "ground_truth.json").read_text())
    assert gt["daemon_exit"] == 0
    assert gt["samples"] > 500  # LOCAL_POSITION_NED at ~50 Hz for the whole flight
    assert [g["result"] for g in gt["gates_result"]] == ["pass", "pass"], gt["gates_result"]
    assert "both gates passed: 1/1" in r.stdout
