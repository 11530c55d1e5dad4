"""Loading a flight by the model's contract: v1 flies as before, v2 gets the v2 pipeline; a v1
model on a course that needs v2 geometry and a v2 model with the wrong metadata are refused
before anything is armed."""

from __future__ import annotations

import math
from dataclasses import replace
from importlib import resources
from pathlib import Path

import pytest

from onboard import contract_v2, preflight
from onboard.config import load_config
from onboard.pipeline import Pipeline
from onboard.pipeline_v2 import PipelineV2
from onboard.policy import OnnxPolicy, PolicyError
from onboard.preflight import EXIT_CONFIG, FlightAbort, load_setup

from .pursuit_model import build_pursuit_onnx, build_pursuit_v2_onnx


def _bundled(name: str) -> Path:
    return Path(str(resources.files("onboard.data").joinpath("courses", f"{name}.toml")))


def _cfg(model: Path, course: Path | None):
    base = load_config(None)
    return replace(base, model_path=model, course_file=course,
                   camera=replace(base.camera, source="udp-detections"))


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("models")
    return {"v1": build_pursuit_onnx(d / "v1.onnx"), "v2": build_pursuit_v2_onnx(d / "v2.onnx")}


def test_a_v1_model_on_the_slalom_is_refused_naming_the_features(models) -> None:
    with pytest.raises(FlightAbort) as e:
        load_setup(_cfg(models["v1"], _bundled("slalom")))
    assert e.value.code == EXIT_CONFIG
    msg = e.value.reason
    assert "kfrl-contract/1" in msg and "'slalom'" in msg and "kfrl-contract/2" in msg
    for k in range(5):  # every static, turned gate is named
        assert f"gates[{k}] static (centre_m)" in msg
    assert "gates[0] heading_deg = 45" in msg and "gates[1] heading_deg = -45" in msg
    # --check says the same, without a vehicle.
    code, why = preflight.check(_cfg(models["v1"], _bundled("slalom")))
    assert code == EXIT_CONFIG and why == msg


def test_a_v1_model_still_flies_a_v1_compatible_course_as_before(models) -> None:
    for course in (None, _bundled("thesis")):
        s = load_setup(_cfg(models["v1"], course))
        assert type(s.pipeline) is Pipeline and not s.policy.v2
        header = preflight.log_header(_cfg(models["v1"], course), s)
        assert header["contract_version"] == "kfrl-contract/1"
        assert "yaw_rate_max_rad_s" not in header


def test_a_v2_model_gets_the_v2_pipeline_and_the_course_from_above(models) -> None:
    cfg = _cfg(models["v2"], _bundled("slalom"))
    s = load_setup(cfg)
    assert isinstance(s.pipeline, PipelineV2) and s.policy.v2
    assert s.policy.obs_dim == contract_v2.OBS_DIM and s.policy.scenario_name == "3d-pursuit-continuous"
    # firmware_params' MPC_YAWRAUTO_MAX is 90, the contract's limit.
    assert s.pipeline.yaw_rate_max_rad_s == pytest.approx(math.radians(90.0))
    h = preflight.log_header(cfg, s)
    assert h["contract_version"] == "kfrl-contract/2"
    assert h["contract"]["kfrl.yaw_rule"] == "face_target"
    assert [g["heading_deg"] for g in h["gates"]] == [45.0, -45.0, 45.0, -45.0, 45.0]
    assert h["gates"][0]["centre_m"] == [8.0, 0.0, -2.5]
    assert h["gates"][0]["normal"] == pytest.approx([math.sqrt(0.5), math.sqrt(0.5), 0.0])
    assert h["yaw_rate_max_rad_s"] == s.pipeline.yaw_rate_max_rad_s
    code, msg = preflight.check(cfg)
    assert code == 0 and "kfrl-contract/2" in msg


def test_a_v2_model_flies_a_v1_course_too(models) -> None:
    s = load_setup(_cfg(models["v2"], None))
    assert isinstance(s.pipeline, PipelineV2)
    assert [type(t).__name__ for t in s.pipeline.trackers] == ["CVTracker", "CVTracker"]


@pytest.mark.parametrize("key,value", [
    ("kfrl.obs_dim", "5"), ("kfrl.obs_layout", "x,y,z"), ("kfrl.action_frame", "world"),
    ("kfrl.yaw_rule", "yaw_rate_action"), ("kfrl.yaw_rate_max_deg_s", "45.0"),
    ("kfrl.yaw_face_near_m", "2.0"), ("kfrl.dt_s", "0.1"), ("kfrl.v_max_m_s", "4.0"),
])
def test_a_v2_model_whose_metadata_differs_is_refused(tmp_path, key, value) -> None:
    path = build_pursuit_v2_onnx(tmp_path / "bad.onnx", meta={key: value})
    with pytest.raises(PolicyError, match=f"kfrl-contract/2 metadata {key}: expected"):
        OnnxPolicy(path)
    with pytest.raises(FlightAbort) as e:
        load_setup(_cfg(path, _bundled("slalom")))
    assert e.value.code == EXIT_CONFIG and key in e.value.reason and repr(value) in e.value.reason


def test_a_v2_model_is_no_thesis_scenario(models) -> None:
    with pytest.raises(PolicyError, match="scenario mismatch"):
        OnnxPolicy(models["v2"], expected_scenario="3d-RSP_DG-continuous")


def test_an_unknown_contract_version_names_both_known_ones(tmp_path) -> None:
    path = build_pursuit_v2_onnx(tmp_path / "v3.onnx", meta={"kfrl.contract_version": "kfrl-contract/3"})
    with pytest.raises(PolicyError, match="'kfrl-contract/1' or 'kfrl-contract/2', found 'kfrl-contract/3'"):
        OnnxPolicy(path)
