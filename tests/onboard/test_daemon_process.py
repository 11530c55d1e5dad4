"""The daemon as a process (``python -m onboard.cli``): watchdog, SIGTERM, and no torch.

Every run here goes through a meta-path hook that makes ``import torch`` (and gymnasium, SB3)
fail, so these flights also prove the daemon never needs them.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onboard import daemon, flightlog
from onboard.contract import DT_S

from ._daemon_support import (
    config_for,
    models,
    running_mock,
    setpoints,
    truth,
    velocity_setpoints_finite,
    wait_for,
    with_product_watchdog,
    write_toml,
)

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]
NO_TORCH = """
import sys
class _Block:
    BANNED = ("torch", "gymnasium", "stable_baselines3")
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in self.BANNED:
            raise ImportError(f"{name} is banned onboard")
        return None
sys.meta_path.insert(0, _Block())
from onboard.cli import main
code = main(sys.argv[1:])
assert not any(m.split(".")[0] in _Block.BANNED for m in sys.modules), "banned module loaded"
sys.exit(code)
"""


def _daemon(args: list[str], out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", NO_TORCH, *args], cwd=REPO,
                            stdout=(out / "daemon.out").open("wb"),
                            stderr=(out / "daemon.err").open("wb"))


@pytest.fixture(scope="module")
def model_paths(tmp_path_factory) -> dict[str, Path]:
    pytest.importorskip("onnx")
    return models(tmp_path_factory.mktemp("models"))


def test_check_runs_without_torch(tmp_path: Path, model_paths) -> None:
    cfg_path = tmp_path / "flight.toml"
    cfg_path.write_text(f'[link]\nurl = "udpin://127.0.0.1:9"\n[model]\npath = '
                        f'"{model_paths["pursuit"]}"\n')
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "--config", str(cfg_path), "--check",
                        "--check-vehicle-s", "0.5"], cwd=REPO, capture_output=True, timeout=60)
    assert r.returncode == 0, r.stderr.decode()
    assert b"ok: course" in r.stdout


def test_check_refuses_a_tampered_model(tmp_path: Path, model_paths) -> None:
    bad = tmp_path / "bad.onnx"
    data = bytearray(model_paths["pursuit"].read_bytes())
    data[-5] ^= 0xFF  # one flipped byte
    bad.write_bytes(bytes(data))
    (tmp_path / "bad.onnx.manifest.json").write_bytes(
        Path(str(model_paths["pursuit"]) + ".manifest.json").read_bytes())
    cfg_path = tmp_path / "flight.toml"
    cfg_path.write_text(f'[model]\npath = "{bad}"\n')
    r = subprocess.run([sys.executable, "-c", NO_TORCH, "--config", str(cfg_path), "--check"],
                       cwd=REPO, capture_output=True, timeout=60)
    assert r.returncode == daemon.EXIT_CONFIG
    assert b"sha256" in r.stdout + r.stderr and b"bad.onnx" in r.stdout + r.stderr


def test_sigterm_mid_flight_holds_flushes_and_exits_zero(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", seed=4, camera="detections") as mock:
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
        toml = write_toml(cfg, tmp_path / "flight.toml")
        log_dir = tmp_path / "log"
        proc = _daemon(["--config", str(toml), "--log-dir", str(log_dir)], tmp_path)
        try:
            st = mock.ready
            from sitl.control import MockControl

            with MockControl(st["control_port"]) as ctl:
                wait_for(lambda: ctl.status()["mode"] == "OFFBOARD", 40.0, "offboard")
                time.sleep(1.0)
                t_sig = ctl.status()["time_s"]
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        t = truth(mock)
    assert code == 0, (tmp_path / "daemon.err").read_text()[-3000:]
    hold = [m for m in t["mode_changes"] if m["t_s"] > t_sig]
    assert hold and hold[0]["to"] == "HOLD" and hold[0]["reason"] == "command"
    _, records = flightlog.read_log(log_dir)
    finish = [r for r in records if r.get("event") == "finish"]
    assert finish and finish[0]["outcome"] == "signal"
    assert any(r.get("kind") == "tick" and r["phase"] == "fly" for r in records)
    summary = json.loads((log_dir / flightlog.SUMMARY_NAME).read_text())
    assert summary["exit_code"] == 0


def _stalled_flight(tmp: Path, model: Path, stall_s: float):
    tmp.mkdir(parents=True, exist_ok=True)
    with running_mock(tmp / "mock", seed=6, camera="detections") as mock:
        cfg = with_product_watchdog(config_for(mock, model, tmp, "udp-detections"))
        toml = write_toml(cfg, tmp / "flight.toml")
        log_dir = tmp / "log"
        proc = _daemon(["--config", str(toml), "--log-dir", str(log_dir),
                        "--fault-stall-at-s", "1.5", "--fault-stall-for-s", str(stall_s)], tmp)
        try:
            code = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        return code, log_dir, setpoints(mock), truth(mock)


def test_watchdog_zeroes_a_stalled_loop_then_holds(tmp_path: Path, model_paths) -> None:
    stall_s = 1.0
    for attempt in range(2):
        tmp = tmp_path / f"flight{attempt}"
        code, log_dir, sps, t = _stalled_flight(tmp, model_paths["pursuit"], stall_s)
        assert code == daemon.EXIT_FAILSAFE, (tmp / "daemon.err").read_text()[-3000:]
        _, records = flightlog.read_log(log_dir)
        stalls = [r for r in records if r.get("event") == "fault_stall"]
        tripped_at_s = json.loads((log_dir / flightlog.SUMMARY_NAME).read_text())[
            "watchdog_tripped_at_s"]
        if stalls and tripped_at_s is not None and tripped_at_s > stalls[0]["t"]:
            break
        # The watchdog tripped before the stall: only a pause of the host (up to 175 ms seen
        # on this VM) does that to the product's 100 ms watchdog. Fly again.
    assert stalls and tripped_at_s > stalls[0]["t"], (stalls, tripped_at_s)
    # The stalled tick kicked the watchdog at its start (its "t"), then blocked the loop.
    stall = next(r for r in records if r.get("event") == "fault_stall")
    last_kick = stall["t"]
    assert any(r.get("event") == "finish" and r["outcome"] == "watchdog" for r in records)
    # MAVSDK re-sends the stale command at 20 Hz; the watchdog's zero must arrive within two
    # control periods of the last kick (plus its 10 ms poll and delivery), and after that no
    # non-zero setpoint may arrive while the loop is still blocked.
    after = [sp for sp in sps if last_kick < sp["t_s"] < stall["t"] + stall_s]
    zero = [sp for sp in after if sp["vx_m_s"] == sp["vy_m_s"] == sp["vz_m_s"] == 0.0]
    assert zero, "no zero setpoint during the stall"
    t_zero = zero[0]["t_s"]
    assert 2 * DT_S <= t_zero - last_kick <= 2 * DT_S + 0.01 + 0.02
    assert all(sp["vx_m_s"] == sp["vy_m_s"] == sp["vz_m_s"] == 0.0
               for sp in after if sp["t_s"] >= t_zero)
    hold = [m for m in t["mode_changes"] if m["t_s"] > last_kick and m["to"] == "HOLD"]
    assert hold and hold[0]["t_s"] < stall["t"] + stall_s  # Hold while the loop was still blocked
    assert velocity_setpoints_finite(sps)
