"""``make demo COURSE=...``: which course file the mock and the daemon get, and which model."""

from __future__ import annotations

from pathlib import Path

from onboard.demo import demo_course, demo_model
from onboard.policy import OnnxPolicy, sha256_bytes

from .pursuit_model import build_pursuit_v2_onnx

DATA = Path(__file__).resolve().parents[2] / "onboard" / "data"


def test_thesis_is_today_s_demo_and_v2_courses_are_flagged() -> None:
    assert demo_course("thesis") == (None, False)
    path, v2 = demo_course("slalom")
    assert path == DATA / "courses" / "slalom.toml" and v2
    assert demo_course("loop")[1]
    assert demo_course(str(DATA / "default_course.toml")) == (DATA / "default_course.toml", False)


def test_the_model_follows_the_course_s_contract(tmp_path: Path, capsys) -> None:
    assert demo_model(DATA, False, pursuit=True) == DATA / "pursuit.onnx"
    assert demo_model(DATA, True, pursuit=True) == DATA / "pursuit_v2.onnx"
    # No trained v2 policy in an empty data folder: the v2 baseline, and a message that says so.
    assert demo_model(tmp_path, True, pursuit=False) == tmp_path / "pursuit_v2.onnx"
    assert "policy_v2.onnx not found" in capsys.readouterr().out
    (tmp_path / "policy_v2.onnx").write_bytes(b"")
    assert demo_model(tmp_path, True, pursuit=False) == tmp_path / "policy_v2.onnx"


def test_the_bundled_v2_baseline_is_the_pursuit_builder_s(tmp_path: Path) -> None:
    bundled = OnnxPolicy(DATA / "pursuit_v2.onnx")
    assert bundled.v2 and bundled.obs_dim == 13
    fresh = build_pursuit_v2_onnx(tmp_path / "p.onnx")
    assert bundled.sha256 == sha256_bytes(fresh.read_bytes())
