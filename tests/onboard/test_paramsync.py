"""``kfrl-onboard params diff|apply`` against the mock PX4 over real MAVSDK (issue 15 part 1).

The mock boots with a params file that differs from ``firmware_params/kfrl.params`` in three
values, as a PX4 with its defaults does. A parameter the vehicle rejects: the mock, like PX4,
stays silent for a PARAM_SET of an unknown name or of a type other than the stored one, so
MAVSDK reports TIMEOUT; an expected file naming such parameters exercises both.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest

from onboard import params, paramsync
from onboard.params import default_params_path
from onboard.vehicle import Vehicle

from ._daemon_support import running_mock

REPO = Path(__file__).resolve().parents[2]
# Three values as PX4's defaults have them (the file wants 0.5, 5, 5.0).
DIFFERING = {"COM_OF_LOSS_T": ("0.500000000000000000", "1.000000000000000000"),
             "COM_OBL_RC_ACT": ("5", "0"),
             "MPC_XY_VEL_MAX": ("5.000000000000000000", "12.000000000000000000")}


def _vehicle_file(tmp_path: Path) -> Path:
    text = default_params_path().read_text()
    for name, (ours, theirs) in DIFFERING.items():
        assert f"{name}\t{ours}\t" in text
        text = text.replace(f"{name}\t{ours}\t", f"{name}\t{theirs}\t")
    out = tmp_path / "vehicle.params"
    out.write_text(text)
    return out


def _rejecting_file(tmp_path: Path) -> Path:
    """kfrl.params, plus a name the vehicle lacks, and MPC_ACC_HOR typed INT32 (stored REAL32)."""
    text = default_params_path().read_text()
    text = text.replace("MPC_ACC_HOR\t3.000000000000000000\t9", "MPC_ACC_HOR\t4\t6")
    out = tmp_path / "rejecting.params"
    out.write_text(text + "1\t1\tKFRL_NOT_THERE\t1\t6\n")
    return out


def _url(mock) -> str:
    return f"udpin://127.0.0.1:{mock.ready['api_port']}"


def _run(mock, command: str, expected_file: Path | None = None, **kw) -> tuple[int, list[str]]:
    lines: list[str] = []
    code = asyncio.run(paramsync.run(command, _url(mock), 1, params.load_params(expected_file),
                                     connect_s=10.0, params_s=10.0, out=lines.append, **kw))
    return code, lines


def _cli(mock, tmp_path: Path, *args: str, answer: str | None = None):
    """The CLI as a user runs it; ``answer`` None = no stdin at all."""
    cfg = tmp_path / "flight.toml"
    cfg.write_text(f'[link]\nurl = "{_url(mock)}"\n[timeouts]\nconnect_s = 10.0\n'
                   f'params_s = 10.0\n')
    return subprocess.run([sys.executable, "-m", "onboard.cli", "params", *args,
                           "--config", str(cfg)], cwd=REPO, input=answer,
                          stdin=subprocess.DEVNULL if answer is None else None,
                          capture_output=True, text=True, timeout=90)


def test_diff_lists_differences_apply_fixes_them_and_a_second_diff_is_clean(tmp_path):
    with running_mock(tmp_path / "mock", camera="off",
                      extra=["--params", str(_vehicle_file(tmp_path))]) as mock:
        code, lines = _run(mock, "diff")
        assert code == paramsync.EXIT_DIFFERENT
        assert lines[0].startswith("3 of 21 parameter(s) differ")
        rows = {ln.split()[0]: ln.split()[1:] for ln in lines[2:]}
        assert rows == {"COM_OF_LOSS_T": ["0.5", "1.0"], "COM_OBL_RC_ACT": ["5", "0"],
                        "MPC_XY_VEL_MAX": ["5.0", "12.0"]}

        res = _cli(mock, tmp_path, "apply", "--yes")
        assert res.returncode == 0, res.stdout + res.stderr
        assert "summary: 3 set, 18 unchanged, 0 rejected" in res.stdout
        for name in DIFFERING:
            assert any(ln.startswith("set") and name in ln for ln in res.stdout.splitlines())

        code, lines = _run(mock, "diff")
        assert (code, lines) == (0, ["vehicle parameters match (21 checked)"])


def test_diff_through_the_cli_names_the_command_that_fixes_it(tmp_path):
    with running_mock(tmp_path / "mock", camera="off",
                      extra=["--params", str(_vehicle_file(tmp_path))]) as mock:
        res = _cli(mock, tmp_path, "diff")
    assert res.returncode == paramsync.EXIT_DIFFERENT, res.stdout + res.stderr
    assert "fix with: kfrl-onboard params apply --config" in res.stdout


def test_a_rejected_parameter_is_reported_and_fails_apply_the_rest_are_set(tmp_path):
    with running_mock(tmp_path / "mock", camera="off",
                      extra=["--params", str(_vehicle_file(tmp_path))]) as mock:
        code, lines = _run(mock, "apply", _rejecting_file(tmp_path), yes=True)
        assert code == paramsync.EXIT_DIFFERENT
        assert lines[-1] == "summary: 3 set, 17 unchanged, 2 rejected"
        rejected = [ln.split()[1] for ln in lines if ln.startswith("rejected")]
        assert rejected == ["MPC_ACC_HOR", "KFRL_NOT_THERE"]
        # The vehicle kept its REAL32 MPC_ACC_HOR; the values that could be set were set.
        code, lines = _run(mock, "diff")
        assert code == 0, lines


def test_apply_is_refused_while_armed_and_sets_nothing(tmp_path):
    async def armed_apply(url: str, expected: dict) -> tuple[int, list[str], dict]:
        v = Vehicle(url, 1)
        lines: list[str] = []
        try:
            async with asyncio.timeout(20.0):
                await v.connect()
                await v.arm()
                code = await paramsync.run_on(v, "apply", expected, params_s=10.0, yes=True,
                                              out=lines.append)
                after = await v.all_params()
        finally:
            v.close()
        return code, lines, after

    with running_mock(tmp_path / "mock", camera="off",
                      extra=["--params", str(_vehicle_file(tmp_path))]) as mock:
        code, lines, after = asyncio.run(armed_apply(_url(mock), params.load_params()))
    assert code == paramsync.EXIT_ARMED
    assert lines[-1].startswith("refused: the vehicle is armed")
    assert after["COM_OF_LOSS_T"] == 1.0 and after["COM_OBL_RC_ACT"] == 0


@pytest.mark.parametrize("answer", [None, "", "n\n"], ids=["no-stdin", "eof", "answer-n"])
def test_apply_without_yes_and_without_a_yes_answer_sets_nothing(tmp_path, answer):
    with running_mock(tmp_path / "mock", camera="off",
                      extra=["--params", str(_vehicle_file(tmp_path))]) as mock:
        res = _cli(mock, tmp_path, "apply", answer=answer)
        assert res.returncode == paramsync.EXIT_DECLINED, res.stdout + res.stderr
        assert "nothing set" in res.stdout
        assert "[y/N]" in res.stderr
        code, _ = _run(mock, "diff")
        assert code == paramsync.EXIT_DIFFERENT


def test_apply_with_a_yes_answer_on_stdin_sets_the_differences(tmp_path):
    with running_mock(tmp_path / "mock", camera="off",
                      extra=["--params", str(_vehicle_file(tmp_path))]) as mock:
        res = _cli(mock, tmp_path, "apply", answer="y\n")
        assert res.returncode == 0, res.stdout + res.stderr
        assert "summary: 3 set, 18 unchanged, 0 rejected" in res.stdout


def test_check_names_the_command_that_fixes_differing_parameters(tmp_path):
    with running_mock(tmp_path / "mock", camera="off",
                      extra=["--params", str(_vehicle_file(tmp_path))]) as mock:
        cfg = tmp_path / "flight.toml"
        cfg.write_text(f'[link]\nurl = "{_url(mock)}"\n')
        res = subprocess.run([sys.executable, "-m", "onboard.cli", "--config", str(cfg),
                              "--check"], cwd=REPO, stdin=subprocess.DEVNULL,
                             capture_output=True, text=True, timeout=90)
    assert res.returncode == 5, res.stdout + res.stderr  # EXIT_PARAMS
    assert "parameters differ: COM_OF_LOSS_T" in res.stdout
    assert f"fix with: kfrl-onboard params apply --config {cfg}" in res.stdout
