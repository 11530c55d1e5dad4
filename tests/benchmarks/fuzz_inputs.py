"""Fuzz every externally parsed input of the daemon and print a table.

Parsers (generators in ``tests/reliability/_fuzz_inputs.py``): detection datagrams, camera
frame datagrams, the JPEG inside a frame, course files, config files, parameter files, the
model manifest. ``--n`` inputs in total, split evenly (the file parsers are slower: they get
the same count). Per parser: inputs, accepted, rejected by reason (the ``WireError.reason`` or
the field the error names; top five), crashes (any exception that is not the documented typed
error: must be 0), peak RSS of this process after the parser.

    .venv/bin/python tests/benchmarks/fuzz_inputs.py --n 100000 [--seed 1]
"""

from __future__ import annotations

import argparse
import os
import random
import resource
import sys
import time
import traceback
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.reliability._fuzz_inputs import FileTargets, datagram_targets


def _quiet_stderr() -> int:
    """libjpeg prints a warning per corrupt JPEG on fd 2: silence it for the run."""
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    os.close(devnull)
    return saved


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=10_000, help="inputs in total")
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    targets = datagram_targets() + FileTargets().targets()
    per = max(1, a.n // len(targets))
    rows = []
    crashes_seen: list[str] = []
    saved = _quiet_stderr()
    t_all = time.perf_counter()
    try:
        for i, t in enumerate(targets):
            rng = random.Random(a.seed * 1000 + i)
            acc = 0
            reasons: Counter[str] = Counter()
            crashes = 0
            t0 = time.perf_counter()
            for _ in range(per):
                x = t.make(rng)
                try:
                    t.run(x)
                    acc += 1
                except t.errors as e:
                    reasons[t.reason(e)] += 1
                except Exception:
                    crashes += 1
                    if len(crashes_seen) < 5:
                        crashes_seen.append(f"{t.name}: {traceback.format_exc(limit=3)}")
            dt = time.perf_counter() - t0
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
            rows.append((t.name, per, acc, reasons, crashes, rss, dt))
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    total = sum(r[1] for r in rows)
    print(f"fuzz: {total} inputs, seed {a.seed}, {time.perf_counter() - t_all:.1f} s")
    print("| parser | inputs | accepted | rejected | rejected by reason (top 5) | crashes "
          "| peak RSS MiB | us/input |")
    print("|---|---:|---:|---:|---|---:|---:|---:|")
    for name, n, acc, reasons, crashes, rss, dt in rows:
        top = ", ".join(f"{k} {v}" for k, v in reasons.most_common(5))
        print(f"| {name} | {n} | {acc} | {sum(reasons.values())} | {top} | {crashes} | "
              f"{rss:.0f} | {1e6 * dt / n:.0f} |")
    for c in crashes_seen:
        print(c)
    return 0 if all(r[4] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
