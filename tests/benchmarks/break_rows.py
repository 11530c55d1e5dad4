"""Break each fault row's behaviour once and see its test fail (issue 14, item 1).

Each ``Break`` is one row: the edits that remove the behaviour (file, original text, broken
text; the original must occur exactly once) and the test that must then fail. The script copies
the repository's files (tracked and untracked, not ignored; never ``runs/``) into a temporary
directory, and for each break: applies its edits there, runs its test with this interpreter
(``-m pytest`` from the copy, so the copy's code is what runs), expects a failure, restores the
files. The working tree is never edited. It prints one Markdown table row per break:

    | row | broken how | test | failed? | failed on |

``failed on`` is the first assertion line pytest reports. ``--control`` first runs every test
unbroken in the copy (each must pass, or its break proves nothing). ``--only F3,F15`` picks rows.

    python tests/benchmarks/break_rows.py [--control] [--only F1,F2] [--keep]

A break whose original text is gone (the code moved on) is reported as ``stale``, not skipped
silently: update its entry.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TEST_TIMEOUT_S = 600


@dataclass(frozen=True)
class Break:
    row: str
    how: str
    test: str  # pytest node id, relative to the repository
    edits: tuple[tuple[str, str, str], ...]  # (file, original, broken)


R = "tests/reliability/"
#: The old default, in both places it lives (the test flights load the bundled TOML).
LINK_LOST_3_S = (
    ("onboard/config.py", "    link_lost_s: float = 2.0", "    link_lost_s: float = 3.0"),
    ("onboard/data/flight.toml", "link_lost_s = 2.0 ", "link_lost_s = 3.0 "),
)
BREAKS: tuple[Break, ...] = (
    Break("F1", "heartbeat-age check removed and `link_lost_s` back to 3.0 (the code before)",
          R + "test_f01_f02_link_loss.py::test_F01_full_link_loss",
          (("onboard/checks.py",
            "    if v.last_heartbeat_s is not None and v.now_s - v.last_heartbeat_s > lim.link_lost_s:\n"
            "        return Outcome.HEARTBEAT_LOST\n", ""),
           *LINK_LOST_3_S)),
    Break("F1/F2", "`failsafe.link_lost_s` back to 3.0 (the heartbeat check kept)",
          R + "test_f01_f02_link_loss.py::test_F01_full_link_loss", LINK_LOST_3_S),
    Break("F1/F2", "`failsafe.link_lost_s` back to 3.0 in the bundled flight.toml only",
          R + "test_f01_f02_link_loss.py::test_link_lost_default_leaves_margin", LINK_LOST_3_S[1:]),
    Break("F2", "heartbeat-age check removed (only MAVSDK's fixed 3 s `connected` left)",
          R + "test_f01_f02_link_loss.py::test_F02_heartbeat_lost_data_flowing",
          (("onboard/checks.py",
            "    if v.last_heartbeat_s is not None and v.now_s - v.last_heartbeat_s > lim.link_lost_s:\n"
            "        return Outcome.HEARTBEAT_LOST\n", ""),)),
    Break("F3", "an exception in the tick is not caught (the code before: the task group fails, "
          "the watchdog is all that is left)",
          R + "test_f03_control_loop_stall.py::test_F03_control_loop_raises",
          (("onboard/control.py", "                self._failed(e)\n                return\n",
            "                raise\n"),)),
    Break("F6", "the capture-time check reports `length` instead of `time`",
          R + "test_f06_bad_detections.py::test_F06_bad_detections",
          (("onboard/wire.py", 'raise WireError("time", ', 'raise WireError("length", '),)),
    Break("F7", "`wait_for_track` bounded by a quarter of `track_wait_s`",
          R + "test_f07_gate_never_visible.py::test_F07_gate_never_visible",
          (("onboard/daemon.py", "await _bounded(self.wait_for_track(), t.track_wait_s,",
            "await _bounded(self.wait_for_track(), t.track_wait_s / 4,"),)),
    Break("F11", "deadline misses and late ticks not counted (their streaks, and so the Holds, kept)",
          # The sustained-misses flight: every tick is late there, so the count is never vacuous
          # (in test_F11_cpu_overload a quiet host may produce no long interval at all).
          R + "test_f11_cpu_overload.py::test_F11_sustained_misses_hold"
              "[None-hold:deadline_misses-max_deadline_misses]",
          (("onboard/schedule.py", "        c.deadline_misses += 1\n", ""),
           ("onboard/schedule.py", "            c.late_ticks += 1\n", ""))),
    Break("F12", "the CLI drops `--force` (`force=False` into the daemon)",
          R + "test_f12_f13_f14_vehicle_refuses.py::test_F12_force_flies_and_still_logs_the_differences",
          (("onboard/cli.py", "daemon.run(cfg, force=a.force,", "daemon.run(cfg, force=False,"),)),
    Break("F13", "no Hold at the exit (`_safe_state` returns at once)",
          R + "test_f12_f13_f14_vehicle_refuses.py::test_F13_offboard_rejected",
          (("onboard/daemon.py",
            "    if v.offboard is None or not tm.armed or tm.mode in (HOLD, LAND):\n        return\n",
            "    return\n"),)),
    Break("F14", "the arm command's result dropped from the error",
          R + "test_f12_f13_f14_vehicle_refuses.py::test_F14_arming_refused",
          (("onboard/vehicle.py", 'raise VehicleError("arm", e.result) from None',
            'raise VehicleError("arm") from None'),)),
    Break("F15", "no zero velocity after a takeover (MAVSDK keeps re-sending the last command)",
          R + "test_f15_operator_takeover.py::test_F15_operator_takeover",
          (("onboard/control.py", '        self._send_zero("takeover")\n', ""),)),
    Break("F17", "the daemon's clock is `time.time_ns()` (only `time.time` was patched before)",
          R + "test_f17_wall_clock_jump.py::test_F17_wall_clock_jump",
          (("onboard/daemon.py", "        clock: Callable[[], float] = time.monotonic,",
            "        clock: Callable[[], float] = lambda: time.time_ns() / 1e9,"),)),
    Break("F17", "the watchdog's default clock is `datetime.datetime.now()` (the old scan missed it)",
          R + "test_f17_wall_clock_jump.py::test_F17_no_wall_clock_in_onboard_deadlines",
          (("onboard/watchdog.py", "import logging\n", "import datetime\nimport logging\n"),
           ("onboard/watchdog.py", "        clock: Callable[[], float] = time.monotonic,",
            "        clock: Callable[[], float] = lambda: datetime.datetime.now().timestamp(),"))),
    Break("F18", "after the confirmed Hold the daemon lands anyway",
          R + "test_f18_signal.py::test_F18_signal_mid_flight[2-hold-HOLD]",
          (("onboard/daemon.py", "    say(want.lower())\n",
            "    say(want.lower())\n    if want == HOLD:\n        await v.land()\n"),)),
    Break("F20", "the autopilot acts on commands and setpoints for any system or component "
          "(the mock's target check removed)",
          R + "test_f20_f21_foreign_and_hostile.py::test_F20_F21_foreign_system_and_hostile_datagrams",
          (("sitl/router.py", "        if target_system not in (0, self.sysid):\n            return False\n"
            "        return target_component is None or target_component in (0, 1)\n",
            "        return True\n"),)),
)


def copy_repo(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, check=True,
                           capture_output=True, text=True).stdout.splitlines()
    for rel in files:
        if rel.startswith("runs/") or not (REPO / rel).is_file():
            continue
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / rel, dest / rel)


PYTEST_FAILED = 1  # pytest's exit code for "tests ran, some failed"; 2-5 are errors


def run_test(root: Path, test: str) -> tuple[bool | None, str]:
    """(passed, the first assertion line or the summary line); passed is None when pytest did
    not run the test to a verdict (a wrong node id, a collection error, a timeout)."""
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                            test], cwd=root, capture_output=True, text=True, env=env,
                           timeout=TEST_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return None, f"timed out after {TEST_TIMEOUT_S} s"
    lines = p.stdout.splitlines()
    first_e = next((ln[1:].strip() for ln in lines if ln.startswith("E ")), "")
    summary = lines[-1].strip() if lines else p.stderr.strip()[-200:]
    if p.returncode not in (0, PYTEST_FAILED):
        return None, f"pytest exit {p.returncode}: {summary}"
    return p.returncode == 0, first_e or summary


def apply(root: Path, b: Break) -> dict[Path, str] | str:
    """The originals of the files ``b`` edits (to restore), or why it cannot be applied."""
    saved: dict[Path, str] = {}
    for rel, original, broken in b.edits:
        path = root / rel
        text = saved.get(path) or path.read_text()
        saved.setdefault(path, text)
        current = path.read_text()
        if current.count(original) != 1:
            for p, t in saved.items():
                p.write_text(t)
            return f"stale: {rel} has the original text {current.count(original)} times"
        path.write_text(current.replace(original, broken))
    return saved


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", default="", help="comma-separated rows, e.g. F3,F15")
    ap.add_argument("--control", action="store_true", help="run each test unbroken first")
    ap.add_argument("--keep", action="store_true", help="keep the temporary copy")
    a = ap.parse_args()
    rows = {r.strip() for r in a.only.split(",") if r.strip()}
    chosen = [b for b in BREAKS if not rows or b.row in rows or set(b.row.split("/")) & rows]
    tmp = Path(tempfile.mkdtemp(prefix="kfrl-break-rows-"))
    bad = 0
    try:
        copy_repo(tmp)
        print("| row | broken how | test | failed? | failed on |")
        print("|---|---|---|---|---|")
        for b in chosen:
            t0 = time.monotonic()
            short = b.test.removeprefix(R)
            if a.control:
                ok, why = run_test(tmp, b.test)
                if ok is not True:
                    bad += 1
                    print(f"| {b.row} | (control, unbroken) | `{short}` | **failed unbroken** | "
                          f"{why} |", flush=True)
                    continue
            saved = apply(tmp, b)
            if isinstance(saved, str):
                bad += 1
                print(f"| {b.row} | {b.how} | `{short}` | {saved} | |", flush=True)
                continue
            try:
                passed, why = run_test(tmp, b.test)
            finally:
                for path, text in saved.items():
                    path.write_text(text)
            bad += passed is not False
            verdict = {True: "**no: still passed**", False: "yes", None: "**error**"}[passed]
            why = why.replace("|", "\\|")[:160]
            print(f"| {b.row} | {b.how} | `{short}` | {verdict} | {why} "
                  f"({time.monotonic() - t0:.0f} s) |", flush=True)
    finally:
        if a.keep:
            print(f"copy kept in {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
