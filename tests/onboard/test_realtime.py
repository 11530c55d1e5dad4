"""``limits.realtime_priority``: the control loop's thread under SCHED_FIFO for the run, or a
warning and normal priority where that is not permitted; never a crash."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import pytest

from onboard import daemon
from onboard.config import ConfigError, FlightConfig, LimitsConfig, load_config
from onboard.realtime import RealtimePriority

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="needs Linux")


@pytest.mark.parametrize("value", ["100", "-1", "1.5", "true", "'high'"])
def test_invalid_priority_is_a_config_error_naming_the_field(tmp_path: Path, value: str) -> None:
    p = tmp_path / "flight.toml"
    p.write_text(f"[limits]\nrealtime_priority = {value}\n")
    with pytest.raises(ConfigError, match=r"limits\.realtime_priority"):
        load_config(p)


def test_default_is_off() -> None:
    assert load_config(None).limits.realtime_priority == 0 == LimitsConfig().realtime_priority


_CHILD = textwrap.dedent("""
    import asyncio, json, os, socket, sys, threading
    from pathlib import Path
    from onboard import daemon
    from onboard.config import CameraConfig, FlightConfig, LimitsConfig, LinkConfig, TimeoutsConfig

    def free_port():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    prio = int(sys.argv[1])
    cfg = FlightConfig(link=LinkConfig(url=f"udpin://127.0.0.1:{free_port()}"),
                       camera=CameraConfig(source="udp-detections", port=free_port()),
                       limits=LimitsConfig(realtime_priority=prio),
                       timeouts=TimeoutsConfig(connect_s=0.5), log_dir=Path(sys.argv[2]))
    seen = {}
    real_connect = daemon.Daemon.connect

    async def connect(self):  # runs on the loop thread, inside run()
        seen["loop"] = [os.sched_getscheduler(0), os.sched_getparam(0).sched_priority]
        box = []
        t = threading.Thread(target=lambda: box.append(os.sched_getscheduler(0)))
        t.start(); t.join()
        seen["new_thread"] = box[0]
        seen["detect_worker"] = await asyncio.get_running_loop().run_in_executor(
            self.executor, os.sched_getscheduler, 0)
        await real_connect(self)

    daemon.Daemon.connect = connect
    code, d = daemon.run(cfg)
    seen.update(code=code, applied=d.realtime_priority, after=os.sched_getscheduler(0),
                summary=d.summary(code)["realtime_priority"])
    print(json.dumps(seen))
""")


@linux_only
@pytest.mark.integration
def test_priority_is_applied_for_the_run_and_restored(tmp_path: Path) -> None:
    """A short-lived daemon process (no autopilot: it gives up after connect_s = 0.5 s)."""
    r = subprocess.run([sys.executable, "-c", _CHILD, "20", str(tmp_path)], capture_output=True,
                       text=True, timeout=60, cwd=Path(__file__).resolve().parents[2])
    assert r.returncode == 0, r.stderr
    seen = json.loads(r.stdout.strip().splitlines()[-1])
    assert seen["code"] == daemon.EXIT_CONNECT
    if seen["applied"] == 0:  # not permitted here (not root, no CAP_SYS_NICE)
        assert "limits.realtime_priority = 20 not applied" in r.stderr
        assert seen["loop"][0] == os.SCHED_OTHER
        return
    assert seen["loop"] == [os.SCHED_FIFO, 20] and seen["applied"] == seen["summary"] == 20
    assert seen["new_thread"] == os.SCHED_FIFO  # MAVSDK's threads, the watchdog: inherited
    assert seen["detect_worker"] == os.SCHED_OTHER  # a frame flood cannot take a core
    assert seen["after"] == os.SCHED_OTHER  # daemon.run may be called in-process


@linux_only
def test_not_permitted_warns_and_continues(monkeypatch, caplog) -> None:
    def refuse(*_a: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING), RealtimePriority(10) as rt:
        assert rt.applied == 0
    assert rt.reason.startswith("Operation not permitted")
    assert "limits.realtime_priority = 10 not applied: Operation not permitted" in caplog.text
    assert "normal priority" in caplog.text


def test_off_touches_nothing(monkeypatch) -> None:
    def boom(*_a: object) -> None:
        raise AssertionError("sched_setscheduler called with realtime_priority = 0")

    monkeypatch.setattr(os, "sched_setscheduler", boom, raising=False)
    with RealtimePriority(0) as rt:
        rt.normal_priority()  # a worker's initializer: nothing to undo either
    assert rt.applied == 0 and rt.reason == ""
    assert daemon.Daemon(FlightConfig()).realtime_priority == 0


@linux_only
def test_leaving_restores_the_threads_scheduling(monkeypatch) -> None:
    """Entered with the privilege (faked: the kernel's answer is what is not under test
    here), left: the policy and parameters the thread had are set back, and a worker thread
    started meanwhile asks for SCHED_OTHER."""
    calls: list[tuple[int, int]] = []
    monkeypatch.setattr(os, "sched_getscheduler", lambda _pid: os.SCHED_OTHER)
    monkeypatch.setattr(os, "sched_getparam", lambda _pid: os.sched_param(0))
    monkeypatch.setattr(os, "sched_setscheduler",
                        lambda _pid, policy, param: calls.append((policy, param.sched_priority)))
    with RealtimePriority(20) as rt:
        assert rt.applied == 20 and rt.reason == ""
        rt.normal_priority()
    assert calls == [(os.SCHED_FIFO, 20), (os.SCHED_OTHER, 0), (os.SCHED_OTHER, 0)]
    rt.normal_priority()  # left: nothing more to undo
    assert len(calls) == 3


@linux_only
def test_check_says_whether_the_priority_can_be_had(monkeypatch) -> None:
    """``--check`` tries SCHED_FIFO on a thread of its own: the answer, never a change to the
    caller's scheduling, and a warning (exit 0: the flight would still fly) where refused."""
    cfg = replace(load_config(None), limits=LimitsConfig(realtime_priority=20))
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    code, msg = daemon.check(cfg)
    assert code == daemon.EXIT_OK
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    if "available (SCHED_FIFO)" not in msg:  # not root, no CAP_SYS_NICE here
        assert "limits.realtime_priority = 20 not available" in msg
        return

    def refuse(*_a: object) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    code, msg = daemon.check(cfg)
    assert code == daemon.EXIT_OK
    assert ("warning: limits.realtime_priority = 20 not available: Operation not permitted "
            "(needs root, CAP_SYS_NICE or an rtprio limit)") in msg
    assert "normal priority" in msg


def test_check_says_nothing_of_priority_when_it_is_off() -> None:
    code, msg = daemon.check(load_config(None))
    assert code == daemon.EXIT_OK and "realtime" not in msg


DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_the_deployment_unit_and_config_agree() -> None:
    """deploy/flight.toml asks for SCHED_FIFO; deploy/kfrl-onboard.service must grant exactly
    that (CAP_SYS_NICE, an rtprio limit at least as high), run that config, and never start a
    flight by itself (no [Install], no restart: a restart would arm again)."""
    cfg = load_config(DEPLOY / "flight.toml")
    assert cfg.limits.realtime_priority == 20
    assert cfg.link.url.startswith("serial://")
    assert cfg.camera.bind == "127.0.0.1"
    assert cfg.log_dir == Path("/var/lib/kfrl/flights")
    unit: dict[str, dict[str, str]] = {}
    section = ""
    for line in (DEPLOY / "kfrl-onboard.service").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            unit[section] = {}
        else:
            key, _, value = line.partition("=")
            unit[section][key] = value
    svc = unit["Service"]
    assert "Install" not in unit and svc["Restart"] == "no"
    assert svc["ExecStart"].split()[1:] == ["--config", "/etc/kfrl/flight.toml"]
    assert svc["ExecStart"].split()[0].endswith("/kfrl-onboard")
    assert svc["AmbientCapabilities"] == "CAP_SYS_NICE" == svc["CapabilityBoundingSet"]
    assert int(svc["LimitRTPRIO"]) >= cfg.limits.realtime_priority
    assert svc["KillSignal"] == "SIGTERM"  # the daemon's plan.on_signal
    assert "/var/lib/kfrl" in svc["ReadWritePaths"].split()  # the log directory above
