"""Run pytest while the whole process tree (pytest, the mock PX4s, the daemons it starts) is
paused now and then: a stand-in for the pauses of this VM (107-175 ms, one or two per full run
at random; docs/safety.md, Known gaps), at a much higher rate, to find the tests that a pause
breaks although it is not what they test.

    python tests/benchmarks/pause_chaos.py                       # the whole suite
    python tests/benchmarks/pause_chaos.py --pause-ms 175 --every-s 2 5 -- tests/reliability

SIGSTOP/SIGCONT of every process in the tree, as a VM pause does: the monotonic clock runs on
and the kernel keeps queueing datagrams meanwhile. Prints one table: pauses injected, tests
passed and failed, and each failing test."""

from __future__ import annotations

import argparse
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def process_tree(root_pid: int) -> list[int]:
    """``root_pid`` and all its descendants, from /proc (Linux only)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue  # gone meanwhile
        children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [root_pid]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, []))
    return out


def _signal_all(pids: list[int], sig: int) -> None:
    for pid in pids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass


def inject_pauses(proc: subprocess.Popen, pause_s: float, every_s: tuple[float, float],
                  seed: int, pauses: list[float]) -> None:
    rng = random.Random(seed)
    while proc.poll() is None:
        time.sleep(rng.uniform(*every_s))
        if proc.poll() is not None:
            break
        pids = process_tree(proc.pid)
        _signal_all(pids, signal.SIGSTOP)
        t0 = time.monotonic()
        time.sleep(pause_s)
        _signal_all(pids, signal.SIGCONT)
        pauses.append(time.monotonic() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pause-ms", type=float, default=175.0,
                   help="length of each pause (default 175: the longest seen here)")
    p.add_argument("--every-s", type=float, nargs=2, default=(2.0, 5.0), metavar=("MIN", "MAX"),
                   help="time between pauses, uniform in [MIN, MAX] s (default 2 5)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", type=Path, default=None, help="also write pytest's output here")
    p.add_argument("pytest_args", nargs="*", help="passed to pytest (after --)")
    a = p.parse_args(argv)
    if not sys.platform.startswith("linux"):
        print("needs Linux (/proc)", file=sys.stderr)
        return 2
    lo, hi = a.every_s
    if not 0.0 < lo <= hi or a.pause_ms <= 0.0:
        p.error("--every-s needs 0 < MIN <= MAX and --pause-ms > 0")
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rf",
           *(a.pytest_args or ["tests"])]
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    pauses: list[float] = []
    th = threading.Thread(target=inject_pauses, daemon=True,
                          args=(proc, a.pause_ms / 1e3, (lo, hi), a.seed, pauses))
    th.start()
    assert proc.stdout is not None
    out = proc.stdout.read()
    code = proc.wait()
    if a.out is not None:
        a.out.write_text(out)
    th.join(timeout=hi + 1.0)
    wall_s = time.monotonic() - t0
    failed = re.findall(r"^FAILED (\S+)", out, flags=re.M)
    counts = dict((k, int(n)) for n, k in re.findall(r"(\d+) (passed|failed|skipped|error)", out))
    print("| pauses | pause ms (median) | wall s | passed | failed | skipped | pytest exit |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    med = sorted(pauses)[len(pauses) // 2] * 1e3 if pauses else 0.0
    print(f"| {len(pauses)} | {med:.0f} | {wall_s:.0f} | {counts.get('passed', 0)} | "
          f"{counts.get('failed', 0)} | {counts.get('skipped', 0)} | {code} |")
    for name in failed:
        print(f"- failed: {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
