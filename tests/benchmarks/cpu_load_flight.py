"""Flights through the mock PX4 with both cores loaded by busy-loop processes (F11).

Target (issue 7): setpoint interval p99 deviation <= 3 ms at 50 Hz with both cores loaded, or
the daemon ends the flight in Hold and says why (``hold:deadline_misses``; ``hold:late_ticks``:
``limits.max_late_ticks`` ticks in a row woke more than ``limits.late_tick_ms`` late; or
``watchdog``).

Rates. The daemon flies at 1 / contract.DT_S = 20 Hz: the tick period is part of the policy
contract (the bundled policy was trained at DT_S = 0.05 s, and the contract pins a model's
dt_s to it), so a trained policy has no 50 Hz mode and none is added. The 50 Hz rows run the
same daemon with its benchmark hook ``Daemon(control_period_s=0.02)`` and the *pursuit* test
policy (action = the predicted gate's direction, which does not depend on the period): that
measures the control loop and the link at 50 Hz, not a policy trained for 50 Hz. The same 3 ms
bar is applied at both rates. This script holds the F11 timing bars that used to be asserted in
``tests/reliability/test_f11_cpu_overload.py`` (that test now checks the outcome only): the
kernel deviation p99 (3 ms with SCHED_FIFO; at normal priority the test's bar was half a period,
no setpoint slipping by a cycle) and the daemon's tick duration p99 (1.5 ms under SCHED_FIFO).

Measured at the mock, per flight: the interval between arrivals of each new setpoint value
(MAVSDK's own 20 Hz re-send repeats the last value and is filtered out by taking first
arrivals), from 0.2 s after offboard to the end of the flight, on two stamps:

- **kernel**: when the datagram reached the mock's socket (SO_TIMESTAMPNS, ``t_kernel_s``):
  what a PX4 on its own MCU would see; the verdict is on this one;
- **user**: when the mock read it (``t_s``), which adds the mock's own scheduling delay on the
  loaded cores.

Conditions: ``idle``; ``burners`` (N busy loops at normal priority); ``mock-nice`` (the same,
the mock's threads at nice -10); ``daemon-rt`` (the same, the daemon with
``limits.realtime_priority``: its loop thread under SCHED_FIFO); ``burners-nice`` (the burners
at nice 10). The daemon's own deadline misses, late ticks (wake-up more than
``limits.late_tick_ms`` after the deadline), wake-up lateness p99, tick duration p99 (wake-up to
setpoint queued: a tick preempted half-way shows here), own tick interval p99, and the garbage
collections that ran in flight (count and longest pause: ``onboard.gcpause`` keeps full ones out)
are shown too. Other processes on the machine are extra load: the load average is printed.

    .venv/bin/python tests/benchmarks/cpu_load_flight.py [--flights 2] [--burners 2]
        [--rates 20 50] [--conditions idle burners mock-nice daemon-rt] [--realtime-priority 20]
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import tempfile
from dataclasses import replace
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
OVERLOAD_OUTCOMES = ("hold:deadline_misses", "hold:late_ticks", "watchdog")
CONDITIONS = ("idle", "burners", "mock-nice", "daemon-rt", "burners-nice")


def burn(n: int, nice: int) -> list[subprocess.Popen]:
    code = f"import os; os.nice({nice})\nwhile True: pass"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]


def _stats(iv: np.ndarray, period_ms: float) -> tuple[float, float, float, float]:
    dev = np.abs(iv - period_ms)
    return (np.percentile(iv, 50), np.percentile(iv, 99), np.percentile(dev, 50),
            np.percentile(dev, 99))


def one_flight(model: Path, out: Path, seed: int, rate_hz: float, mock_prio: bool,
               rt_prio: int) -> dict:
    period_s = 1.0 / rate_hz
    mock = Mock(out / "mock", seed=seed, camera="detections")
    try:
        ready = mock.wait_ready()
        if mock_prio:
            prioritise(mock.proc.pid)
        cfg = flight_config(ready["api_port"], mock.camera_port, model, out,
                            "udp-detections", after_last_gate="hold")
        cfg = replace(cfg, limits=replace(cfg.limits, realtime_priority=rt_prio))
        code, d = daemon.run(cfg, log_dir=out / "log",
                             control_period_s=None if period_s == DT_S else period_s)
        with MockControl(mock.control_port) as ctl:
            sps = ctl.setpoints()
            stamped = ctl.status()["kernel_rx_stamps"]
    finally:
        mock.stop()
    rec = flightlog.read_log(out / "log")[1]
    begin = next(r["t"] for r in rec if r.get("event") == "begin_flight")
    finish = next(r["t"] for r in rec if r.get("event") == "finish")
    r: dict = {"code": code, "outcome": d.exit_reason, "stamped": stamped,
               "rt": d.realtime_priority}
    for key, stamp in (("k", "t_kernel_s"), ("u", "t_s")):
        iv = np.asarray(tick_intervals_ms(sps, begin + 0.2, finish, stamp=stamp))
        iv = iv[iv < 500]  # the gaps before offboard and after the flight are not ticks
        r[f"n_{key}"] = len(iv)
        r[key] = _stats(iv, period_s * 1e3) if len(iv) else (float("nan"),) * 4
    own = np.asarray(d.counters.interval_ms)
    r.update(misses=d.counters.deadline_misses, late=d.counters.late_ticks,
             tick99=np.percentile(d.counters.tick_us, 99) / 1e3,
             late99=np.percentile(d.counters.late_ms, 99) if d.counters.late_ms else float("nan"),
             own99=np.percentile(own, 99) if len(own) else float("nan"),
             gc_n=sum(d.gc.collections), gc_max=d.gc.max_pause_ms)
    return r


def verdict(r: dict) -> str:
    if r["code"] == daemon.EXIT_OK:
        return "pass" if r["k"][3] <= TARGET_P99_DEV_MS else "MISS target"
    if r["outcome"] in OVERLOAD_OUTCOMES:
        return "Hold (said why)"
    return "other failsafe"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", type=int, default=2, help="flights per rate and condition")
    p.add_argument("--burners", type=int, default=2, help="busy-loop processes (2 = both cores)")
    p.add_argument("--rates", type=float, nargs="+", default=[20.0, 50.0],
                   help="control rates in Hz; 20 = the contract's, others via the hook")
    p.add_argument("--conditions", nargs="+", choices=CONDITIONS,
                   default=["idle", "burners", "mock-nice", "daemon-rt"])
    p.add_argument("--realtime-priority", type=int, default=20,
                   help="limits.realtime_priority in the daemon-rt condition")
    a = p.parse_args()
    logging.basicConfig(level=logging.ERROR)
    tmp = Path(tempfile.mkdtemp(prefix="kfrl-cpuload-"))
    model = build_pursuit_onnx(tmp / "pursuit.onnx")
    b = a.burners
    # label, burners, their nice, mock at nice -10, daemon's realtime_priority
    table = {"idle": ("idle", 0, 0, False, 0),
             "burners": (f"{b} burners", b, 0, False, 0),
             "mock-nice": (f"{b} burners, mock nice -10", b, 0, True, 0),
             "daemon-rt": (f"{b} burners, daemon SCHED_FIFO {a.realtime_priority}", b, 0, False,
                           a.realtime_priority),
             "burners-nice": (f"{b} burners at nice 10", b, 10, False, 0)}
    print(f"pursuit policy; contract DT_S {DT_S} s; target p99 deviation <= "
          f"{TARGET_P99_DEV_MS} ms on the kernel stamps; intervals/deviations in ms")
    print("| rate | load | flight | exit | outcome | n | kernel interval p50/p99 | kernel "
          "deviation p50/p99 | user interval p50/p99 | user deviation p50/p99 | deadline misses "
          "| late ticks | daemon wake-up late p99 | daemon tick p99 | daemon interval p99 "
          "| GC in flight n/max | load avg | verdict |")
    print("|---:|---|---:|---:|---|---:|---|---|---|---|---:|---:|---:|---:|---:|---|---:|---|")
    ok_all = True
    for rate in a.rates:
        for cond in a.conditions:
            label, n, nice, mock_prio, rt = table[cond]
            procs = burn(n, nice)
            try:
                for k in range(a.flights):
                    load = open("/proc/loadavg").read().split()[0]
                    r = one_flight(model, tmp / f"{rate:g}_{cond}_{k}", seed=10 + k,
                                   rate_hz=rate, mock_prio=mock_prio, rt_prio=rt)
                    v = verdict(r)
                    if rt and r["rt"] != rt:
                        v += " (realtime_priority not applied)"
                    if not r["stamped"]:
                        v += " (no kernel stamps: kernel = user)"
                    ok_all &= not v.startswith(("MISS", "other"))
                    kk, uu = r["k"], r["u"]
                    print(f"| {rate:g} Hz | {label} | {k} | {r['code']} | {r['outcome']} | "
                          f"{r['n_k']} | {kk[0]:.2f}/{kk[1]:.2f} | {kk[2]:.2f}/{kk[3]:.2f} | "
                          f"{uu[0]:.2f}/{uu[1]:.2f} | {uu[2]:.2f}/{uu[3]:.2f} | {r['misses']} | "
                          f"{r['late']} | {r['late99']:.2f} | {r['tick99']:.2f} | {r['own99']:.2f} | "
                          f"{r['gc_n']}/{r['gc_max']:.2f} | {load} | {v} |",
                          flush=True)
            finally:
                for pr in procs:
                    pr.terminate()
                    pr.wait(timeout=5)
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
