"""Where a flight log lands, for each way of giving the config (issue 15 part 2).

The rule: a relative ``[log] dir`` (or ``--log-dir``) resolves against the working directory,
never the config file's directory and so never the installed package; an absolute one is used as
it is. The end-to-end cases run ``kfrl-onboard`` from another working directory against a link
with no vehicle behind it: the daemon opens its log before connecting, exits 3 after
``timeouts.connect_s``, and the log directory it wrote is where the rule says.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

import onboard
from onboard.config import load_config
from onboard.demo import free_udp_port

REPO = Path(__file__).resolve().parents[2]
PACKAGE_DATA = Path(onboard.__file__).resolve().parent / "data"


def test_default_config_logs_under_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert load_config(None).log_dir == tmp_path / "runs" / "flights"


def test_the_bundled_config_given_explicitly_logs_under_the_working_directory(tmp_path,
                                                                              monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = load_config(PACKAGE_DATA / "flight.toml")  # the issue's `--config onboard/data/...`
    assert cfg.log_dir == tmp_path / "runs" / "flights"
    assert PACKAGE_DATA not in cfg.log_dir.parents


def test_a_config_elsewhere_logs_under_the_working_directory_not_beside_it(tmp_path,
                                                                          monkeypatch):
    work, conf = tmp_path / "work", tmp_path / "conf"
    work.mkdir()
    conf.mkdir()
    (conf / "flight.toml").write_text('[log]\ndir = "logs"\n[model]\npath = "m.onnx"\n')
    monkeypatch.chdir(work)
    cfg = load_config(conf / "flight.toml")
    assert cfg.log_dir == work / "logs"
    assert cfg.model_path == conf / "m.onnx"  # inputs still resolve beside the config


def test_an_absolute_log_dir_is_used_as_it_is(tmp_path, monkeypatch):
    (tmp_path / "flight.toml").write_text(f'[log]\ndir = "{tmp_path / "abs"}"\n')
    monkeypatch.chdir(REPO)
    assert load_config(tmp_path / "flight.toml").log_dir == tmp_path / "abs"


def _fly_without_vehicle(cwd: Path, config: Path, *extra: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "onboard.cli", "--config", str(config), *extra],
                          cwd=cwd, env=env, stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=60)


def _config(path: Path, log_dir: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(f'[link]\nurl = "udpin://127.0.0.1:{free_udp_port()}"\n'
                    f'[timeouts]\nconnect_s = 0.5\n[log]\ndir = "{log_dir}"\n')
    return path


def _logs(directory: Path) -> list[Path]:
    return sorted(p.parent for p in directory.rglob("summary.json"))


@pytest.mark.parametrize("how", ["relative", "absolute", "--log-dir"])
def test_the_flight_log_lands_where_the_rule_says(tmp_path, how):
    work, conf, absolute = tmp_path / "work", tmp_path / "conf", tmp_path / "abs"
    work.mkdir()
    extra: tuple[str, ...] = ()
    if how == "relative":
        config, expected_parent = _config(conf / "flight.toml", "logs"), work / "logs"
    elif how == "absolute":
        config, expected_parent = _config(conf / "flight.toml", str(absolute)), absolute
    else:
        config = _config(conf / "flight.toml", "logs")
        extra, expected_parent = ("--log-dir", "exact/here"), work / "exact"
    res = _fly_without_vehicle(work, config, *extra)
    assert res.returncode == 3, res.stdout + res.stderr  # no autopilot: the log is still written
    landed = _logs(tmp_path)
    assert len(landed) == 1, (landed, res.stdout)
    if how == "--log-dir":
        assert landed == [work / "exact" / "here"]
    else:
        assert landed[0].parent == expected_parent  # <dir>/<timestamp>/
    assert f"log {landed[0]}" in res.stdout or f"log {landed[0].relative_to(work)}" in res.stdout
    assert not (conf / "logs").exists()
