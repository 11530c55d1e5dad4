"""F12 (parameters differ; and flown with ``--force``), F13 (offboard switch rejected), F14
(arming refused)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from onboard import cli, daemon, flightlog

from tests.onboard._daemon_support import config_for, running_mock, write_toml

from ._flight import fly, is_zero

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
DIFFERENCES = ("MPC_XY_VEL_MAX: expected 5.0, found 12.0",
               "MPC_Z_VEL_MAX_DN: expected 1.5, found 2.5")


def _differ(_mock, ctl) -> None:
    ctl.set_param("MPC_XY_VEL_MAX", 12.0)
    ctl.set_param("MPC_Z_VEL_MAX_DN", 2.5)


def test_F12_parameters_differ(tmp_path: Path, model_paths, caplog) -> None:
    f = fly(tmp_path, model_paths["pursuit"], seed=1, before=_differ)
    assert f.code == daemon.EXIT_PARAMS
    for line in DIFFERENCES:
        assert line in f.daemon.exit_reason and line in caplog.text
    assert not f.truth["final"]["armed"] and not f.setpoints
    assert not [m for m in f.truth["mode_changes"] if m["reason"] == "command"]
    # --force is opt-in only: the CLI's default does not force.
    assert cli._fly_parser().parse_args([]).force is False


def test_F12_force_flies_and_still_logs_the_differences(tmp_path: Path, model_paths,
                                                        caplog) -> None:
    """``kfrl-onboard --force`` (the CLI, in this process): the same differing parameters are
    accepted, it arms and flies both gates, and every difference is still logged."""
    log_dir = tmp_path / "log"
    with running_mock(tmp_path / "mock", seed=1, camera="detections") as mock:
        from sitl.control import MockControl

        with MockControl(mock.control_port) as ctl:
            _differ(mock, ctl)
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
        toml = write_toml(cfg, tmp_path / "flight.toml")
        code = cli.main(["--config", str(toml), "--force", "--log-dir", str(log_dir)])
        time.sleep(0.3)
        with MockControl(mock.control_port) as ctl:
            truth = ctl.ground_truth()
            sps = ctl.setpoints()
    assert code == daemon.EXIT_OK
    summary = json.loads((log_dir / flightlog.SUMMARY_NAME).read_text())
    assert summary["exit_reason"] == "done" and len(summary["gates_passed"]) == 2
    assert [e for e in truth["events"] if e["kind"] == "armed"]  # it armed ...
    assert [m for m in truth["mode_changes"] if m["to"] == "OFFBOARD"]  # ... and flew offboard
    assert [sp for sp in sps if not is_zero(sp)]
    # The differences, each named, in the daemon's log and in the flight log.
    for line in DIFFERENCES:
        assert f"parameter differs: {line}" in caplog.text
    assert "--force: flying with 2 differing parameter(s)" in caplog.text
    params_event = [r for r in flightlog.read_log(log_dir)[1] if r.get("event") == "params"]
    assert params_event and sorted(params_event[0]["differences"]) == sorted(DIFFERENCES)


def test_F13_offboard_rejected(tmp_path: Path, model_paths, caplog) -> None:
    """The switch is refused on every attempt; meanwhile the vehicle is moved out of the mode
    the take-off left it in (TAKEOFF, or the Hold that ends it: a mode between), and the
    refusal fault ends with the last attempt. So the Hold at the end is the daemon's own doing
    (by command, after the last refusal), not what the take-off left behind."""
    retries = 3  # plan.offboard_retries, the default

    def refuse_then_end(_mock, ctl, marks) -> None:
        def attempts_failed() -> int:
            return sum("offboard start attempt" in r.getMessage() for r in caplog.records)

        t_end = time.monotonic() + 60.0
        while attempts_failed() < 1 and time.monotonic() < t_end:
            time.sleep(0.005)
        ctl.set_mode("POSCTL")  # out of Hold while the daemon retries
        while attempts_failed() < retries and time.monotonic() < t_end:
            time.sleep(0.005)
        ctl.nack(MAV_CMD_DO_SET_MODE, False)  # the daemon waits 0.2 s before it gives up
        marks["last_refusal"] = ctl.status()["time_s"]

    f = fly(tmp_path, model_paths["pursuit"], seed=1, fault=refuse_then_end,
            before=lambda _m, ctl: ctl.nack(MAV_CMD_DO_SET_MODE, True))
    assert f.code == daemon.EXIT_OFFBOARD
    assert f.daemon.cfg.plan.offboard_retries == retries
    assert f"after {retries} attempts" in f.daemon.exit_reason
    assert caplog.text.count("offboard start attempt") == retries  # bounded
    # From the operator's switch on: the mode between, then Hold by our command after the last
    # refusal, and nothing else: the clean exit is the daemon's. (Counted from the operator's
    # change itself, not from a time window: the take-off's own Hold may land just before it.)
    changes = f.truth["mode_changes"]
    between = [i for i, m in enumerate(changes) if m["reason"] == "operator"]
    assert len(between) == 1 and changes[between[0]]["to"] == "POSCTL"
    assert [m["to"] for m in changes[between[0]:]] == ["POSCTL", "HOLD"]
    final_hold = f.modes_after(f.marks["last_refusal"])
    assert final_hold and final_hold[-1]["to"] == "HOLD" and final_hold[-1]["reason"] == "command"
    assert f.truth["final"]["mode"] == "HOLD" and f.truth["final"]["armed"]
    assert not [m for m in f.truth["mode_changes"] if m["to"] == "OFFBOARD"]
    # A fresh (zero) setpoint before every attempt, and never anything else.
    assert f.setpoints and all(is_zero(sp) for sp in f.setpoints)


def test_F14_arming_refused(tmp_path: Path, model_paths, caplog) -> None:
    f = fly(tmp_path, model_paths["pursuit"], seed=1,
            before=lambda _m, ctl: ctl.nack(MAV_CMD_COMPONENT_ARM_DISARM, True))
    assert f.code == daemon.EXIT_ARM != 0
    # The mock answered MAV_RESULT_DENIED; MAVSDK's name for it is what the daemon reports.
    assert f.daemon.exit_reason == "arming refused: arm: COMMAND_DENIED"
    assert "flight aborted: arming refused: arm: COMMAND_DENIED" in caplog.text
    assert not f.truth["final"]["armed"] and not f.setpoints
    assert not [e for e in f.truth["events"] if e["kind"] == "armed"]
