"""F12 (parameters differ), F13 (offboard switch rejected), F14 (arming refused)."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard import cli, daemon

from ._flight import fly

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400


def test_F12_parameters_differ(tmp_path: Path, model_paths, caplog) -> None:
    def change(_mock, ctl) -> None:
        ctl.set_param("MPC_XY_VEL_MAX", 12.0)
        ctl.set_param("MPC_Z_VEL_MAX_DN", 2.5)

    f = fly(tmp_path, model_paths["pursuit"], seed=1, before=change)
    assert f.code == daemon.EXIT_PARAMS
    for line in ("MPC_XY_VEL_MAX: expected 5.0, found 12.0",
                 "MPC_Z_VEL_MAX_DN: expected 1.5, found 2.5"):
        assert line in f.daemon.exit_reason and line in caplog.text
    assert not f.truth["final"]["armed"] and not f.setpoints
    assert not [m for m in f.truth["mode_changes"] if m["reason"] == "command"]
    # --force is opt-in only: the CLI's default does not force.
    assert cli._fly_parser().parse_args([]).force is False


def test_F13_offboard_rejected(tmp_path: Path, model_paths, caplog) -> None:
    f = fly(tmp_path, model_paths["pursuit"], seed=1,
            before=lambda _m, ctl: ctl.nack(MAV_CMD_DO_SET_MODE, True))
    assert f.code == daemon.EXIT_OFFBOARD
    retries = f.daemon.cfg.plan.offboard_retries
    assert f"after {retries} attempts" in f.daemon.exit_reason
    assert caplog.text.count("offboard start attempt") == retries  # bounded
    assert f.truth["final"]["mode"] == "HOLD" and f.truth["final"]["armed"]  # clean, in Hold
    assert not [m for m in f.truth["mode_changes"] if m["to"] == "OFFBOARD"]
    # A fresh (zero) setpoint before every attempt, and never anything else.
    assert f.setpoints and all(sp["vx_m_s"] == sp["vy_m_s"] == sp["vz_m_s"] == 0.0
                               for sp in f.setpoints)


def test_F14_arming_refused(tmp_path: Path, model_paths, caplog) -> None:
    f = fly(tmp_path, model_paths["pursuit"], seed=1,
            before=lambda _m, ctl: ctl.nack(MAV_CMD_COMPONENT_ARM_DISARM, True))
    assert f.code == daemon.EXIT_ARM != 0
    assert f.daemon.exit_reason.startswith("arming refused: ")
    assert len(f.daemon.exit_reason) > len("arming refused: ")  # the reason is shown
    assert "arming refused" in caplog.text
    assert not f.truth["final"]["armed"] and not f.setpoints
