"""``kfrl-onboard``: fly, check, replay and plot.

    kfrl-onboard --config flight.toml              fly (exit codes: see onboard.daemon)
    kfrl-onboard --config flight.toml --check      validate config, course, parameter file and
                                                   model; compare a reachable vehicle's params
    kfrl-onboard --config flight.toml --force      fly although parameters differ (a human asks)
    kfrl-onboard replay LOG                        re-run the pipeline on a flight log; exit 0
                                                   only if every setpoint is reproduced exactly
    kfrl-onboard plot LOG [--out PNG]              views, velocity and latency as a PNG
    kfrl-onboard params diff [--config flight.toml]     vehicle vs params file; exit 1 if differ
    kfrl-onboard params apply [--config ...] [--yes]    set what differs, read back (onboard.paramsync)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import sys
from pathlib import Path

from onboard.config import ConfigError, load_config


def _fly_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kfrl-onboard", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=None, help="flight TOML (default: bundled)")
    p.add_argument("--check", action="store_true", help="validate only, never arm")
    p.add_argument("--check-vehicle-s", type=float, default=5.0,
                   help="with --check: how long to look for a vehicle to compare parameters")
    p.add_argument("--force", action="store_true",
                   help="fly although vehicle parameters differ (only when a human asks)")
    p.add_argument("--log-dir", type=Path, default=None, help="write the flight log exactly here")
    p.add_argument("--fault-stall-at-s", type=float, default=None, help=argparse.SUPPRESS)
    p.add_argument("--fault-stall-for-s", type=float, default=1.0, help=argparse.SUPPRESS)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _replay_main(argv: list[str]) -> int:
    from onboard.flightlog import replay

    p = argparse.ArgumentParser(prog="kfrl-onboard replay")
    p.add_argument("log", type=Path)
    p.add_argument("--model", type=Path, default=None, help="override the logged model path")
    a = p.parse_args(argv)
    res = replay(a.log, a.model)
    print(json.dumps(res))
    return 0 if res["mismatches"] == 0 and res["ticks"] > 0 else 1


def _plot_main(argv: list[str]) -> int:
    from onboard.plot import plot

    p = argparse.ArgumentParser(prog="kfrl-onboard plot")
    p.add_argument("log", type=Path)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    print(plot(a.log, a.out))
    return 0


def _params_fix_hint(config: Path | None) -> str:
    cfg = "" if config is None else f" --config {config}"
    return (f"fix with: kfrl-onboard params apply{cfg}  (or review first: "
            f"kfrl-onboard params diff{cfg})")


def _params_main(argv: list[str]) -> int:
    from onboard import params, paramsync

    p = argparse.ArgumentParser(prog="kfrl-onboard params", description=paramsync.__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=("diff", "apply"))
    p.add_argument("--config", type=Path, default=None, help="flight TOML (default: bundled)")
    p.add_argument("--file", type=Path, default=None,
                   help="params file (default: the config's [model] params_file)")
    p.add_argument("--connect-s", type=float, default=None,
                   help="how long to look for the vehicle (default: timeouts.connect_s)")
    p.add_argument("--yes", action="store_true", help="apply: do not ask for confirmation")
    a = p.parse_args(argv)
    try:
        cfg = load_config(a.config)
        expected = params.load_params(a.file or cfg.params_file)
    except (ConfigError, params.ParamsError) as e:
        print(f"refused: {e}", file=sys.stderr)
        return paramsync.EXIT_CONFIG
    code = asyncio.run(paramsync.run(
        a.command, cfg.link.url, cfg.link.autopilot_sysid, expected,
        connect_s=cfg.timeouts.connect_s if a.connect_s is None else a.connect_s,
        params_s=cfg.timeouts.params_s, yes=a.yes, stdin=sys.stdin,
        out=lambda m: print(m, flush=True)))
    if a.command == "diff" and code == paramsync.EXIT_DIFFERENT:
        print(_params_fix_hint(a.config))
    return code


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "replay":
        return _replay_main(argv[1:])
    if argv and argv[0] == "plot":
        return _plot_main(argv[1:])
    if argv and argv[0] == "params":
        return _params_main(argv[1:])
    a = _fly_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not a.verbose:
        logging.getLogger("mavsdk").setLevel(logging.WARNING)
    from onboard import daemon

    try:
        cfg = load_config(a.config)
    except ConfigError as e:
        print(f"config refused: {e}", file=sys.stderr)
        return daemon.EXIT_CONFIG
    if a.check:
        code, msg = daemon.check(cfg)
        print(msg)
        if code != daemon.EXIT_OK:
            return code
        from onboard.signing_check import signing_report

        print(signing_report(cfg.link), flush=True)
        vcode, vmsg = asyncio.run(daemon.check_vehicle(cfg, a.check_vehicle_s))
        print(vmsg)
        if vcode == daemon.EXIT_PARAMS:
            print(_params_fix_hint(a.config))
        # No vehicle in reach is fine for --check; a reachable one with other params is not.
        return vcode if vcode == daemon.EXIT_PARAMS else daemon.EXIT_OK
    faults = daemon.Faults(a.fault_stall_at_s, a.fault_stall_for_s)
    code, d = daemon.run(cfg, force=a.force, log_dir=a.log_dir, faults=faults,
                         progress=lambda m: print(m, flush=True))
    print(f"exit {code}: {d.exit_reason or 'ok'}; log {d.log_dir}", flush=True)
    if code == daemon.EXIT_PARAMS:
        print(_params_fix_hint(a.config), flush=True)
    return code


if __name__ == "__main__":
    sys.exit(main())
