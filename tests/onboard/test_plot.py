"""``kfrl-onboard plot``: the matplotlib figure (axes, units, legends: the Figure object, not
pixels), from a daemon flight against the mock; the OpenCV fallback when matplotlib is missing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyulog
import pytest

from onboard import daemon, flightlog, plot, ulog

from ._daemon_support import config_for, models, running_mock

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory) -> Path:
    """One real flight: the daemon (real MAVSDK) through both gates of the mock PX4."""
    pytest.importorskip("onnx")
    tmp = tmp_path_factory.mktemp("flight")
    model = models(tmp)["pursuit"]
    with running_mock(tmp / "mock", seed=11, camera="detections") as mock:
        code, d = daemon.run(config_for(mock, model, tmp, "udp-detections"), log_dir=tmp / "log")
    assert code == daemon.EXIT_OK, d.exit_reason
    assert [k for k, _ in d.gates_passed] == [0, 1]
    return tmp / "log"


@pytest.mark.integration
def test_figure_has_the_views_velocity_and_latency_with_units(flight_log: Path) -> None:
    pytest.importorskip("matplotlib")  # the plot extra; the fallback test covers its absence
    fig = plot.figure(flight_log)
    header, records = flightlog.read_log(flight_log)
    ticks = [r for r in records if r["kind"] == "tick"]
    gate_x = header["gate_x_m"]
    assert len(gate_x) == 2
    top, side, vel, lat = fig.axes
    assert (top.get_xlabel(), top.get_ylabel()) == ("x north [m]", "y east [m]")
    assert (side.get_xlabel(), side.get_ylabel()) == ("x north [m]", "altitude (-z) [m]")
    assert vel.get_ylabel() == "velocity [m/s]" and "[s]" in vel.get_xlabel()
    assert lat.get_ylabel() == "latency [µs]" and "[s]" in lat.get_xlabel()
    for ax in (top, side):
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert {"swing range (course)", "detected gate centres", "vehicle", "pass point"} <= set(labels)
        # One swing path per gate, and a pass point on each gate's x.
        assert sum(1 for ln in ax.get_lines() if ln.get_color() == "tab:green") == len(gate_x)
        passes = [ln for ln in ax.get_lines() if ln.get_marker() == "x"]
        assert [float(ln.get_xdata()[0]) for ln in passes] == pytest.approx(gate_x)
    legend = [t.get_text() for t in vel.get_legend().get_texts()]
    assert {"commanded north", "measured north", "commanded down", "measured down"} <= set(legend)
    measured_north = next(ln for ln in vel.get_lines() if ln.get_label() == "measured north")
    assert np.array_equal(measured_north.get_ydata(), [r["vel"][0] for r in ticks])
    assert len(lat.get_lines()[0].get_ydata()) == len(ticks)


@pytest.mark.integration
def test_a_real_flight_writes_its_ulog(flight_log: Path) -> None:
    u = pyulog.ULog(str(flight_log / ulog.ULOG_NAME))
    ticks = [r for r in flightlog.read_log(flight_log)[1] if r["kind"] == "tick"]
    sp = u.get_dataset("kfrl_setpoint").data
    assert len(sp["timestamp"]) == len(ticks) > 100
    assert np.all(np.diff(sp["timestamp"].astype(np.int64)) > 0)
    assert list(sp["vx_m_s"]) == [r["sp"][0] for r in ticks]
    modes = u.get_dataset("kfrl_mode").data
    assert len(modes["timestamp"]) >= 2  # the phases and PX4 modes changed during the flight
    assert {d.multi_id for d in u.data_list if d.name == "kfrl_detection"} == {0, 1}


@pytest.mark.integration
def test_cli_plot_writes_the_png(flight_log: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "f.png"
    res = subprocess.run([sys.executable, "-m", "onboard.cli", "plot", str(flight_log), "--out",
                          str(out)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert out.stat().st_size > 10_000 and plot.NO_MATPLOTLIB not in res.stderr


def test_without_matplotlib_the_opencv_png_and_a_message(tmp_path: Path, monkeypatch,
                                                         capsys) -> None:
    from .test_flightlog import _fly_synthetic

    log_dir = _fly_synthetic(tmp_path, n_ticks=40)
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib -> ImportError
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    out = plot.plot(log_dir)
    assert out == log_dir / plot.PNG_NAME and out.stat().st_size > 0
    assert plot.NO_MATPLOTLIB in capsys.readouterr().err
