"""Flights through the mock PX4 with both cores loaded by busy-loop processes (F11).

The daemon ticks at 1 / contract.DT_S = 20 Hz: the tick rate is part of the policy contract
(the policy was trained at DT_S = 0.05 s), so there is no 50 Hz mode to benchmark. Per
condition (idle; N burners at normal priority; the same with the mock's threads at nice -10,
since it stands in for PX4 on its own MCU; N burners at nice 10, i.e. the daemon with the
higher priority a companion computer should give it) and flight: exit and outcome, setpoint
interval at the mock
(first arrival of each new value, MAVSDK's own re-send filtered) p50/p99, its deviation from
the period p50/p99, the daemon's deadline misses, and its own tick interval p99.

Target (issue 7): p99 deviation <= 3 ms (stated for 50 Hz; applied here at 20 Hz), or the
daemon ends the flight in Hold and says why (``hold:deadline_misses``, ``hold:late_ticks``:
``limits.max_late_ticks`` ticks in a row woke more than ``limits.late_tick_ms`` late, or
``watchdog``). The mock's arrival stamps include the mock's own scheduling delay (it runs on
the same loaded cores; a real PX4 does not), so the daemon's own wake-up lateness is shown too.

    .venv/bin/python tests/benchmarks/cpu_load_flight.py [--flights 2] [--burners 2]
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from onboard import daemon, flightlog
from onboard.contract import DT_S
from onboard.demo import Mock, flight_config
from sitl.control import MockControl
from tests.onboard.pursuit_model import build_pursuit_onnx
from tests.reliability._flight import prioritise, tick_intervals_ms

TARGET_P99_DEV_MS = 3.0


def burn(n: int, nice: int) -> list[subprocess.Popen]:
    code = f"import os; os.nice({nice})\nwhile True: pass"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]


def one_flight(model: Path, out: Path, seed: int, mock_prio: bool) -> dict:
    mock = Mock(out / "mock", seed=seed, camera="detections")
    try:
        ready = mock.wait_ready()
        if mock_prio:
            prioritise(mock.proc.pid)
        cfg = flight_config(ready["api_port"], mock.camera_port, model, out,
                            "udp-detections", after_last_gate="hold")
        code, d = daemon.run(cfg, log_dir=out / "log")
        with MockControl(mock.control_port) as ctl:
            sps = ctl.setpoints()
    finally:
        mock.stop()
    rec = flightlog.read_log(out / "log")[1]
    begin = next(r["t"] for r in rec if r.get("event") == "begin_flight")
    finish = next(r["t"] for r in rec if r.get("event") == "finish")
    iv = np.asarray(tick_intervals_ms(sps, begin + 0.2, finish))
    iv = iv[iv < 500]
    dev = np.abs(iv - DT_S * 1e3)
    own = np.asarray(d.counters.interval_ms)
    return {"code": code, "outcome": d.exit_reason, "n": len(iv),
            "iv50": np.percentile(iv, 50), "iv99": np.percentile(iv, 99),
            "dev50": np.percentile(dev, 50), "dev99": np.percentile(dev, 99),
            "misses": d.counters.deadline_misses, "late": d.counters.late_ticks,
            "late99": np.percentile(d.counters.late_ms, 99) if d.counters.late_ms else float("nan"),
            "own99": np.percentile(own, 99) if len(own) else float("nan")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", type=int, default=2)
    p.add_argument("--burners", type=int, default=2)
    a = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    tmp = Path(tempfile.mkdtemp(prefix="kfrl-cpuload-"))
    model = build_pursuit_onnx(tmp / "pursuit.onnx")
    b = a.burners
    conditions = [("idle", 0, 0, False), (f"{b} burners", b, 0, False),
                  (f"{b} burners, mock nice -10", b, 0, True),
                  (f"{b} burners at nice 10", b, 10, False)]
    print(f"tick 20 Hz (contract DT_S {DT_S} s); load average "
          f"{open('/proc/loadavg').read().split()[:3]}")
    print("| load | flight | exit | outcome | n | interval p50/p99 ms | deviation p50/p99 ms "
          "| deadline misses | late ticks | daemon wake-up late p99 ms | daemon interval p99 ms "
          "| verdict |")
    print("|---|---:|---:|---|---:|---|---|---:|---:|---:|---:|---|")
    ok_all = True
    for label, n, nice, mock_prio in conditions:
        procs = burn(n, nice)
        try:
            for k in range(a.flights):
                r = one_flight(model, tmp / f"{label.replace(' ', '_')}_{k}", seed=10 + k,
                               mock_prio=mock_prio)
                if r["code"] == daemon.EXIT_OK:
                    verdict = "pass" if r["dev99"] <= TARGET_P99_DEV_MS else "MISS target"
                elif r["outcome"] in ("hold:deadline_misses", "hold:late_ticks", "watchdog"):
                    verdict = "Hold (said why)"
                else:
                    verdict = "other failsafe"
                ok_all &= verdict != "MISS target"
                print(f"| {label} | {k} | {r['code']} | {r['outcome']} | {r['n']} | "
                      f"{r['iv50']:.2f}/{r['iv99']:.2f} | {r['dev50']:.2f}/{r['dev99']:.2f} | "
                      f"{r['misses']} | {r['late']} | {r['late99']:.2f} | {r['own99']:.2f} | "
                      f"{verdict} |", flush=True)
        finally:
            for pr in procs:
                pr.terminate()
                pr.wait(timeout=5)
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
