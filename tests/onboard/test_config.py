"""Flight config: defaults load, every bad field is refused with a message naming it."""

from __future__ import annotations

from pathlib import Path

import pytest

from onboard.config import ConfigError, FlightConfig, check_link_url, load_config


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "flight.toml"
    p.write_text(text)
    return p


def test_bundled_default_loads_and_matches_the_dataclass_defaults() -> None:
    cfg = load_config(None)
    assert cfg.link.url == "udpin://127.0.0.1:14540"
    assert cfg.camera.source == "udp-frames"
    assert cfg.plan == FlightConfig().plan
    assert cfg.timeouts == FlightConfig().timeouts
    assert cfg.resolved_model_path().name == "policy.onnx"


@pytest.mark.parametrize(
    ("url", "needle"),
    [
        ("udpin://:14540", "explicit host"),
        ("udp://127.0.0.1:14540", "deprecated udpout"),
        ("udpin://127.0.0.1:99999", "port"),
        ("http://x", "expected udpin"),
    ],
)
def test_bad_link_urls_are_refused_with_the_fix(url: str, needle: str) -> None:
    with pytest.raises(ConfigError, match=r"link\.url") as e:
        check_link_url(url)
    assert needle in str(e.value)


def test_good_link_urls_pass() -> None:
    for url in ("udpin://0.0.0.0:14540", "udpin://127.0.0.1:14541", "serial:///dev/ttyUSB0:921600"):
        assert check_link_url(url) == url


@pytest.mark.parametrize(
    ("toml", "field"),
    [
        ("[link]\nurl = 'udp://127.0.0.1:1'\n", "link.url"),
        ("[link]\nautopilot_sysid = 0\n", "link.autopilot_sysid"),
        ("[camera]\nsource = 'webcam'\n", "camera.source"),
        ("[camera]\nport = 70000\n", "camera.port"),
        ("[plan]\nafter_last_gate = 'crash'\n", "plan.after_last_gate"),
        ("[plan]\non_signal = 'rtl'\n", "plan.on_signal"),
        ("[limits]\nmax_nonfinite_actions = 0\n", "limits.max_nonfinite_actions"),
        ("[failsafe]\ncoast_s = -1.0\n", "failsafe.coast_s"),
        ("[timeouts]\ntrack_wait_s = 'soon'\n", "timeouts.track_wait_s"),
        ("[plan]\ntakeoff_alt = 3\n", "plan"),
        ("[bogus]\nx = 1\n", "unknown section"),
        ("[model]\npath = 3\n", "model.path"),
    ],
)
def test_bad_fields_are_named(tmp_path: Path, toml: str, field: str) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(_write(tmp_path, toml))
    assert field in str(e.value)
    assert str(tmp_path) in str(e.value)  # the file is named too


def test_relative_paths_resolve_against_the_config_file(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, "[model]\npath = 'm/policy.onnx'\n[log]\ndir = 'logs'\n"))
    assert cfg.model_path == tmp_path / "m" / "policy.onnx"
    # The log is an output: against the working directory (issue 15; tests/onboard/test_logpaths.py)
    assert cfg.log_dir == Path.cwd() / "logs"
    assert cfg.course_file is None  # empty: bundled


def test_not_toml_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "[link\n"))


def test_oversized_config_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="bytes"):
        load_config(_write(tmp_path, "#" * 70_000))
