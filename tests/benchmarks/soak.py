"""Soak: repeated missions on one mock PX4, the daemon in this process, real MAVSDK.

Each mission: ``reset`` the mock (on the ground, disarmed), fly the pursuit policy on the
detections path (``Daemon.run``), read what the mock received. Reported per mission: exit code
and reason, gates passed, this process's RSS, the daemon's tick p99 (us) and the setpoint
interval p99 at the mock (ms). At the end: passes, failsafes by reason, RSS after the first
mission vs at the end (growth %), latency drift (median of the first vs the last five missions).

    nice .venv/bin/python tests/benchmarks/soak.py --duration-s 1800 [--out runs/soak]

Exit status 0 when every mission passed or failed safe for a stated reason (exit code 10/11
with a reason, vehicle not left in OFFBOARD) and RSS grew < 10 % after the first mission.
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from onboard import daemon
from onboard.contract import DT_S
from onboard.demo import Mock, flight_config
from sitl.control import MockControl
from tests.onboard.pursuit_model import build_pursuit_onnx
from tests.reliability._flight import tick_intervals_ms

SAFE_CODES = (daemon.EXIT_FAILSAFE, daemon.EXIT_TAKEOVER)


def rss_mib(pid: int | str = "self") -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def mission(mock: Mock, model: Path, out: Path, k: int) -> dict:
    with MockControl(mock.control_port) as ctl:
        ctl.reset()
        t_start = ctl.status()["time_s"]
    time.sleep(0.5)  # let the reset's heartbeat and position settle
    cfg = flight_config(mock.ready["api_port"], mock.camera_port, model, out,
                        "udp-detections", after_last_gate="hold")
    log_dir = out / f"log{k % 2}"  # keep two logs on disk, not hundreds
    shutil.rmtree(log_dir, ignore_errors=True)
    code, d = daemon.run(cfg, log_dir=log_dir)
    time.sleep(0.3)
    with MockControl(mock.control_port) as ctl:
        sps = ctl.setpoints(since_s=t_start)
        st = ctl.status()
    fly_t = [sp["t_s"] for sp in sps]
    iv = np.asarray(tick_intervals_ms(sps, min(fly_t, default=0), max(fly_t, default=0)))
    iv = iv[iv < 500]
    tick = np.asarray(d.counters.tick_us)
    return {
        "k": k, "code": code, "reason": d.exit_reason, "gates": len(d.gates_passed),
        "final_mode": st["mode"], "rss_mib": rss_mib(), "mock_rss_mib": rss_mib(mock.proc.pid),
        "tick_p99_us": float(np.percentile(tick, 99)) if len(tick) else float("nan"),
        "iv_p99_ms": float(np.percentile(iv, 99)) if len(iv) else float("nan"),
        "dev_p99_ms": float(np.percentile(np.abs(iv - DT_S * 1e3), 99)) if len(iv) else
        float("nan"),
        "misses": d.counters.deadline_misses,
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=120.0)
    p.add_argument("--out", type=Path, default=None)
    p.add_argument("--seed", type=int, default=11)
    a = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    out = a.out or Path(tempfile.mkdtemp(prefix="kfrl-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    model = build_pursuit_onnx(out / "pursuit.onnx")
    mock = Mock(out / "mock", seed=a.seed, camera="detections")
    rows: list[dict] = []
    t0 = time.monotonic()
    print(f"soak {a.duration_s:.0f} s, out {out}", flush=True)
    print(f"{'k':>4} {'t_s':>7} {'code':>4} {'reason':<24} {'gates':>5} {'mode':<8} "
          f"{'rss MiB':>8} {'mock MiB':>8} {'tick p99 us':>11} {'iv p99 ms':>9} "
          f"{'dev p99 ms':>10} {'misses':>6}", flush=True)
    try:
        mock.wait_ready()
        k = 0
        while time.monotonic() - t0 < a.duration_s:
            r = mission(mock, model, out, k)
            rows.append(r)
            print(f"{k:>4} {time.monotonic() - t0:>7.1f} {r['code']:>4} {r['reason']:<24.24} "
                  f"{r['gates']:>5} {r['final_mode']:<8} {r['rss_mib']:>8.1f} "
                  f"{r['mock_rss_mib']:>8.1f} {r['tick_p99_us']:>11.0f} {r['iv_p99_ms']:>9.2f} "
                  f"{r['dev_p99_ms']:>10.2f} {r['misses']:>6}", flush=True)
            k += 1
    finally:
        mock.stop()
    return report(rows)


def report(rows: list[dict]) -> int:
    if not rows:
        print("no mission completed")
        return 1
    passes = [r for r in rows if r["code"] == daemon.EXIT_OK and r["reason"] == "done"]
    safe = [r for r in rows if r["code"] in SAFE_CODES and r["reason"]
            and r["final_mode"] != "OFFBOARD"]
    other = [r for r in rows if r not in passes and r not in safe]
    rss_first, rss_end = rows[0]["rss_mib"], rows[-1]["rss_mib"]
    growth = 100.0 * (rss_end - rss_first) / rss_first
    head, tail = rows[:5], rows[-5:]

    def med(rs: list[dict], key: str) -> float:
        return float(np.nanmedian([r[key] for r in rs]))

    print("\nsummary")
    print("| missions | passed | failed safe | other | RSS after 1st MiB | RSS end MiB | growth % "
          "| mock RSS 1st/end MiB |")
    print(f"| {len(rows)} | {len(passes)} | {len(safe)} | {len(other)} | {rss_first:.1f} | "
          f"{rss_end:.1f} | {growth:+.1f} | {rows[0]['mock_rss_mib']:.1f}/"
          f"{rows[-1]['mock_rss_mib']:.1f} |")
    print("failsafe reasons:", dict(Counter(r["reason"] for r in safe)) or "none")
    if other:
        print("NOT safe/explained:", [(r["k"], r["code"], r["reason"]) for r in other])
    print(f"| latency (median of 5) | first | last |\n|---|---|---|\n"
          f"| tick p99 us | {med(head, 'tick_p99_us'):.0f} | {med(tail, 'tick_p99_us'):.0f} |\n"
          f"| setpoint interval p99 ms | {med(head, 'iv_p99_ms'):.2f} | "
          f"{med(tail, 'iv_p99_ms'):.2f} |\n"
          f"| interval deviation p99 ms | {med(head, 'dev_p99_ms'):.2f} | "
          f"{med(tail, 'dev_p99_ms'):.2f} |")
    ok = not other and growth < 10.0
    print("verdict:", "OK" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
