"""``kfrl-onboard params diff|apply``: the vehicle's parameters against ``firmware_params/``.

    kfrl-onboard params diff  [--config flight.toml] [--file X.params]   exit 0 equal, 1 differ
    kfrl-onboard params apply [--config flight.toml] [--file X.params] [--yes]

``apply`` sets only what differs, reads each value back from the vehicle (a fresh PARAM_REQUEST_READ,
not MAVSDK's cache), and prints one line per parameter (set / unchanged / rejected). It exits 1 if
any was rejected, ``EXIT_ARMED`` while the vehicle is armed (nothing is set), and
``EXIT_DECLINED`` when the confirmation is not given: without ``--yes`` it asks on stdin, and no
stdin or end of input means no.

Protocol quirks. PX4 answers a PARAM_SET with the PARAM_VALUE it now holds, and stays silent for
an unknown name or a type that differs from the stored one: MAVSDK then reports TIMEOUT after its
own retries (about 3 s), or WRONG_TYPE at once when the list it fetched knows the type. Both count
as rejected. A vehicle may also accept a set and clamp the value: the read-back catches that.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TextIO

from onboard import params
from onboard.preflight import EXIT_CONFIG, EXIT_CONNECT, EXIT_OK
from onboard.vehicle import Vehicle, VehicleError

__all__ = ["EXIT_ARMED", "EXIT_CONFIG", "EXIT_CONNECT", "EXIT_DECLINED", "EXIT_DIFFERENT",
           "EXIT_OK", "ParamOutcome", "apply_differences", "confirmed", "diff_lines", "run",
           "run_on"]

EXIT_DIFFERENT = 1  # diff: parameters differ; apply: at least one was rejected
EXIT_ARMED = 12  # apply refused: the vehicle is armed
EXIT_DECLINED = 13  # apply: the confirmation was not given

SET = "set"
UNCHANGED = "unchanged"
REJECTED = "rejected"


@dataclass(frozen=True)
class ParamOutcome:
    name: str
    status: str  # SET / UNCHANGED / REJECTED
    expected: float | int
    before: float | int | None  # None: the vehicle did not list it
    after: float | int | None  # read back; None when the read failed
    detail: str = ""

    def __str__(self) -> str:
        line = (f"{self.status:9s} {self.name:16s} file {self.expected!r:>12}  "
                f"vehicle {_show(self.before)} -> {_show(self.after)}")
        return f"{line}  ({self.detail})" if self.detail else line


def _show(v: float | int | None) -> str:
    return "missing" if v is None else repr(v)


def diff_lines(diffs: list[params.ParamDifference]) -> list[str]:
    """One row per difference: name, file value, vehicle value."""
    rows = [f"{'name':16s} {'file':>14s} {'vehicle':>14s}"]
    rows += [f"{d.name:16s} {d.expected!r:>14} {_show(d.found):>14}" for d in diffs]
    return rows


async def _armed(v: Vehicle, timeout_s: float) -> bool:
    """The first armed state the vehicle reports; unknown within ``timeout_s`` counts as armed,
    since applying parameters to a vehicle that may be flying is what this refuses."""
    try:
        async with asyncio.timeout(timeout_s):
            async for armed in v.armed_states():
                return armed
    except TimeoutError:
        pass
    return True


async def _set_one(v: Vehicle, exp: params.ExpectedParam, before: float | int | None,
                   timeout_s: float) -> ParamOutcome:
    def outcome(status: str, after: float | int | None, detail: str = "") -> ParamOutcome:
        return ParamOutcome(exp.name, status, exp.value, before, after, detail)

    try:
        async with asyncio.timeout(timeout_s):
            await v.set_param(exp.name, exp.value, exp.param_type)
    except (VehicleError, TimeoutError) as e:
        return outcome(REJECTED, before, str(e) or "no answer")
    try:
        async with asyncio.timeout(timeout_s):
            after = await v.get_param(exp.name, exp.param_type)
    except (VehicleError, TimeoutError) as e:
        return outcome(REJECTED, None, f"read-back failed: {e or 'no answer'}")
    if params.compare({exp.name: exp}, {exp.name: after}):
        return outcome(REJECTED, after, "vehicle kept another value")
    return outcome(SET, after)


async def apply_differences(v: Vehicle, expected: Mapping[str, params.ExpectedParam],
                            found: Mapping[str, float | int],
                            timeout_s: float) -> list[ParamOutcome]:
    """Set each differing parameter and read it back; the rest are UNCHANGED. File order."""
    differing = {d.name for d in params.compare(expected, found)}
    out = []
    for name, exp in expected.items():
        if name in differing:
            out.append(await _set_one(v, exp, found.get(name), timeout_s))
        else:
            out.append(ParamOutcome(name, UNCHANGED, exp.value, found[name], found[name]))
    return out


def confirmed(stdin: TextIO | None, prompt: Callable[[str], None]) -> bool:
    """``y``/``yes`` on stdin; no stdin, end of input or anything else is no."""
    prompt("apply these values to the vehicle? [y/N] ")
    if stdin is None:
        return False
    try:
        answer = stdin.readline()
    except (OSError, ValueError):  # closed or unreadable stdin: no answer is no
        return False
    return answer.strip().lower() in ("y", "yes")


async def run(command: str, url: str, sysid: int, expected: Mapping[str, params.ExpectedParam],
              *, connect_s: float, params_s: float, yes: bool = False,
              stdin: TextIO | None = None, out: Callable[[str], None] = print) -> int:
    """``diff`` or ``apply`` against the vehicle at ``url``; returns the exit code."""
    v = Vehicle(url, sysid)
    try:
        try:
            async with asyncio.timeout(connect_s):
                await v.connect()
        except (TimeoutError, VehicleError) as e:
            out(f"no vehicle: {e!r} on {url} (sysid {sysid})")
            return EXIT_CONNECT
        return await run_on(v, command, expected, params_s=params_s, yes=yes, stdin=stdin,
                            out=out)
    finally:
        v.close()


async def run_on(v: Vehicle, command: str, expected: Mapping[str, params.ExpectedParam], *,
                 params_s: float, yes: bool = False, stdin: TextIO | None = None,
                 out: Callable[[str], None] = print) -> int:
    """``diff`` or ``apply`` on a connected vehicle."""
    try:
        async with asyncio.timeout(params_s):
            found = await v.all_params()
    except (TimeoutError, VehicleError) as e:
        out(f"vehicle parameters not read: {e!r}")
        return EXIT_CONNECT
    diffs = params.compare(expected, found)
    if not diffs:
        out(f"vehicle parameters match ({len(expected)} checked)")
        return EXIT_OK
    out(f"{len(diffs)} of {len(expected)} parameter(s) differ:")
    for row in diff_lines(diffs):
        out(row)
    if command == "diff":
        return EXIT_DIFFERENT
    return await _apply(v, expected, found, params_s, yes, stdin, out)


async def _apply(v: Vehicle, expected: Mapping[str, params.ExpectedParam],
                 found: Mapping[str, float | int], params_s: float, yes: bool,
                 stdin: TextIO | None, out: Callable[[str], None]) -> int:
    if await _armed(v, params_s):
        out("refused: the vehicle is armed (or did not say it is not); nothing set")
        return EXIT_ARMED
    if not yes:
        if not confirmed(stdin, lambda s: print(s, end="", flush=True, file=sys.stderr)):
            out("not confirmed (answer y, or pass --yes); nothing set")
            return EXIT_DECLINED
        if await _armed(v, params_s):  # armed while the question was open
            out("refused: the vehicle armed while asking; nothing set")
            return EXIT_ARMED
    outcomes = await apply_differences(v, expected, found, params_s)
    for o in outcomes:
        if o.status != UNCHANGED:  # the unchanged are counted, not listed
            out(str(o))
    counts = {s: sum(o.status == s for o in outcomes) for s in (SET, UNCHANGED, REJECTED)}
    out(f"summary: {counts[SET]} set, {counts[UNCHANGED]} unchanged, {counts[REJECTED]} rejected")
    return EXIT_DIFFERENT if counts[REJECTED] else EXIT_OK
