"""How often, and for how long, this machine stops running us: a thread at SCHED_FIFO 50
(where permitted) sleeps 1 ms at a time and reports every gap between two wake-ups longer than
``--threshold-ms``. At that priority no other process here can delay it, so a long gap is the
machine (a VM paused by its host, an SMI), not the scheduler.

    python tests/benchmarks/host_pause_probe.py --duration-s 1800

Prints one row per gap (wall time, monotonic gap, wall-clock gap), then a summary table.
"""

from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration-s", type=float, default=600.0)
    p.add_argument("--threshold-ms", type=float, default=30.0,
                   help="report gaps longer than this (default 30)")
    a = p.parse_args(argv)
    if a.duration_s <= 0.0 or a.threshold_ms <= 1.0:
        p.error("--duration-s must be > 0 and --threshold-ms > 1")
    policy = "normal priority"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        policy = "SCHED_FIFO 50"
    except (AttributeError, OSError) as e:
        print(f"not real-time ({e}): gaps include this machine's scheduling", file=sys.stderr)
    threshold_s = a.threshold_ms / 1e3
    gaps_ms: list[float] = []
    t_end = time.monotonic() + a.duration_s
    last, last_wall = time.monotonic(), time.time()
    print("| at (UTC) | gap ms | wall-clock gap ms |")
    print("|---|---:|---:|")
    while last < t_end:
        time.sleep(0.001)
        now, now_wall = time.monotonic(), time.time()
        if now - last > threshold_s:
            gaps_ms.append((now - last) * 1e3)
            print(f"| {time.strftime('%H:%M:%S', time.gmtime(now_wall))} | "
                  f"{gaps_ms[-1]:.1f} | {(now_wall - last_wall) * 1e3:.1f} |", flush=True)
        last, last_wall = now, now_wall
    print()
    print("| probe | duration s | threshold ms | gaps | longest ms |")
    print("|---|---:|---:|---:|---:|")
    print(f"| {policy} | {a.duration_s:.0f} | {a.threshold_ms:.0f} | {len(gaps_ms)} | "
          f"{max(gaps_ms, default=0.0):.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
