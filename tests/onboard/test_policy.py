"""OnnxPolicy: runs a verified model, refuses every tampered or mismatched one with a message
naming the file, the check, and expected vs found. Models are built with onnx.helper (no torch:
this is the onboard side)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from onnx import TensorProto, helper, numpy_helper

from onboard import contract
from onboard.contract import Scenario
from onboard.policy import OnnxPolicy, PolicyError, manifest_path_for, write_manifest

SC_3D = Scenario("3d", "dynamic", "random", "continuous")  # obs 5, act 3
SC_2D = Scenario("2d", "static", "fixed", "discrete")  # obs 2, 4 moves

RNG = np.random.default_rng(3)
W_3D = RNG.normal(size=(5, 3)).astype(np.float32)
B_3D = RNG.normal(size=(3,)).astype(np.float32)
W_2D = RNG.normal(size=(2, 4)).astype(np.float32)


def _write(
    path: Path,
    scenario: Scenario,
    *,
    in_shape: list | None = None,
    in_type: int = TensorProto.FLOAT,
    out_type: int | None = None,
    meta: dict[str, str] | None = None,
    manifest: bool = True,
) -> Path:
    """A policy file as kfrl-export writes it: continuous tanh(obs @ W + b) -> "action";
    discrete obs @ W -> "q_values" and its argmax -> "action"."""
    in_shape = in_shape or [1, scenario.obs_dim]
    obs = helper.make_tensor_value_info("obs", in_type, in_shape)
    if scenario.actions == "discrete":
        nodes = [
            helper.make_node("MatMul", ["obs", "W"], ["q_values"]),
            helper.make_node("ArgMax", ["q_values"], ["action"], axis=1, keepdims=0),
        ]
        inits = [numpy_helper.from_array(W_2D, "W")]
        outs = [
            helper.make_tensor_value_info("action", out_type or TensorProto.INT64, [1]),
            helper.make_tensor_value_info("q_values", TensorProto.FLOAT, [1, 4]),
        ]
    else:
        nodes = [
            helper.make_node("MatMul", ["obs", "W"], ["h"]),
            helper.make_node("Add", ["h", "B"], ["z"]),
            helper.make_node("Tanh", ["z"], ["action"]),
        ]
        inits = [numpy_helper.from_array(W_3D, "W"), numpy_helper.from_array(B_3D, "B")]
        outs = [helper.make_tensor_value_info("action", out_type or TensorProto.FLOAT, [1, 3])]
    graph = helper.make_graph(nodes, "policy", [obs], outs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    md = {**contract.metadata(scenario), "kfrl.algo": "test", **(meta or {})}
    for k, v in md.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    path.write_bytes(model.SerializeToString())
    if manifest:
        write_manifest(path, md, {"ok": True})
    return path


def _save(graph, path: Path, scenario: Scenario = SC_3D) -> Path:
    """A hand-made graph with correct metadata and a matching manifest."""
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    md = contract.metadata(scenario)
    for k, v in md.items():
        e = model.metadata_props.add()
        e.key, e.value = k, v
    path.write_bytes(model.SerializeToString())
    write_manifest(path, md, {})
    return path


def _refused(match: str, *args, **kwargs) -> str:
    with pytest.raises(PolicyError, match=match) as ei:
        OnnxPolicy(*args, **kwargs)
    return str(ei.value)


def test_continuous_act_matches_reference(tmp_path):
    p = OnnxPolicy(_write(tmp_path / "p.onnx", SC_3D), expected_scenario=SC_3D.name)
    assert p.scenario == SC_3D
    assert p.sha256 == json.loads(manifest_path_for(p.path).read_text())["sha256"]
    obs = RNG.uniform(-1, 1, (50, 5))
    for o in obs:  # float64 input is accepted and converted
        a = p.act(o)
        assert a.dtype == np.float32 and a.shape == (3,)
        np.testing.assert_allclose(a, np.tanh(o.astype(np.float32) @ W_3D + B_3D), atol=1e-6)
    first = p.act(obs[0])
    first_copy = first.copy()
    p.act(obs[1])
    np.testing.assert_array_equal(first, first_copy)  # the caller's array is not overwritten


def test_discrete_act_is_argmax_int(tmp_path):
    p = OnnxPolicy(_write(tmp_path / "d.onnx", SC_2D))
    seen = set()
    for o in RNG.uniform(-1, 1, (100, 2)).astype(np.float32):
        a = p.act(o)
        assert isinstance(a, int)
        assert a == int(np.argmax(o @ W_2D))
        np.testing.assert_allclose(p.q_values[0], o @ W_2D, atol=1e-6)
        seen.add(a)
    assert len(seen) > 1


def test_symbolic_batch_is_accepted(tmp_path):
    p = OnnxPolicy(_write(tmp_path / "p.onnx", SC_3D, in_shape=["batch", 5]))
    o = np.full(5, 0.2, np.float32)
    np.testing.assert_allclose(p.act(o), np.tanh(o @ W_3D + B_3D), atol=1e-6)


def test_missing_file(tmp_path):
    msg = _refused("model file not found", tmp_path / "nope.onnx")
    assert "nope.onnx" in msg


def test_missing_manifest_refused_unless_allowed(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D, manifest=False)
    msg = _refused("manifest missing", path)
    assert "p.onnx.manifest.json" in msg
    assert OnnxPolicy(path, allow_no_manifest=True).scenario == SC_3D


def test_truncated_file(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    msg = _refused("size mismatch", path)
    assert f"manifest says {len(data)} bytes, file is {len(data) // 2} bytes" in msg
    # Without a manifest the damage still cannot get through onnxruntime.
    _refused("not a loadable ONNX model", path, allow_no_manifest=True, manifest=tmp_path / "x")


def test_flipped_byte(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    want = json.loads(manifest_path_for(path).read_text())["sha256"]
    msg = _refused("sha256 mismatch", path)
    assert f"manifest says {want}" in msg and str(path) in msg


def test_manifest_given_as_path_or_mapping(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D)
    moved = tmp_path / "elsewhere.json"
    manifest_path_for(path).rename(moved)
    assert OnnxPolicy(path, manifest=moved).scenario == SC_3D
    m = json.loads(moved.read_text())
    assert OnnxPolicy(path, manifest=m).sha256 == m["sha256"]
    m["sha256"] = "ab" * 32
    _refused("sha256 mismatch: manifest says abab", path, manifest=m)


def test_wrong_contract_version(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D, meta={"kfrl.contract_version": "kfrl-contract/0"})
    msg = _refused("contract version mismatch", path)
    assert repr(contract.CONTRACT_VERSION) in msg and "'kfrl-contract/0'" in msg


@pytest.mark.parametrize("key", ["kfrl.dt_s", "kfrl.v_max_m_s", "kfrl.pos_scale_m",
                                 "kfrl.vel_scale_m_s"])
def test_wrong_contract_constant(tmp_path, key):
    path = _write(tmp_path / "p.onnx", SC_3D, meta={key: "0.123"})
    msg = _refused(f"contract constant {key}", path)
    assert "'0.123'" in msg


def test_scenario_mismatch_and_bad_metadata(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D)
    msg = _refused("scenario mismatch", path, expected_scenario=Scenario("3d", "static"))
    assert SC_3D.name in msg
    _refused("expected_scenario: scenario name 'nonsense'", path, expected_scenario="nonsense")
    bad = _write(tmp_path / "b.onnx", SC_3D, meta={"kfrl.scenario": "garbage"})
    _refused("kfrl.scenario", bad)
    dim = _write(tmp_path / "c.onnx", SC_3D, meta={"kfrl.obs_dim": "7"})
    _refused("kfrl.obs_dim: scenario 3d-RSP_DG-continuous needs 5, found '7'", dim)


def test_wrong_input_shape(tmp_path):
    # A valid graph with a 6-wide input: only the declared shape is wrong.
    path = _write_wrong_width(tmp_path / "w.onnx")
    msg = _refused("input 'obs' shape", path)
    assert "expected [1, 5], found [1, 6]" in msg


def _write_wrong_width(path: Path) -> Path:
    obs = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 6])
    out = helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 3])
    w = numpy_helper.from_array(np.zeros((6, 3), np.float32), "W")
    graph = helper.make_graph([helper.make_node("MatMul", ["obs", "W"], ["action"])], "g",
                              [obs], [out], initializer=[w])
    return _save(graph, path)


def test_non_float_input(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D, in_type=TensorProto.DOUBLE)
    with pytest.raises(PolicyError) as ei:
        # A double MatMul with float weights does not even load; either way it is refused.
        OnnxPolicy(path)
    assert str(path) in str(ei.value)
    ok = _write(tmp_path / "i.onnx", SC_2D, out_type=TensorProto.INT32)
    with pytest.raises(PolicyError, match=r"ArgMax|dtype|loadable"):
        OnnxPolicy(ok)


def test_non_float_input_with_valid_graph(tmp_path):
    # A valid graph that declares a double input (Cast inside): only our dtype check stops it.
    obs = helper.make_tensor_value_info("obs", TensorProto.DOUBLE, [1, 5])
    out = helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 3])
    nodes = [
        helper.make_node("Cast", ["obs"], ["f"], to=TensorProto.FLOAT),
        helper.make_node("MatMul", ["f", "W"], ["action"]),
    ]
    graph = helper.make_graph(nodes, "g", [obs], [out],
                              initializer=[numpy_helper.from_array(W_3D, "W")])
    path = _save(graph, tmp_path / "d.onnx")
    msg = _refused("input 'obs' dtype", path)
    assert "expected tensor(float), found tensor(double)" in msg


def test_wrong_output_name_and_extra_output(tmp_path):
    obs = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 5])
    out = helper.make_tensor_value_info("act", TensorProto.FLOAT, [1, 3])
    graph = helper.make_graph([helper.make_node("MatMul", ["obs", "W"], ["act"])], "g", [obs],
                              [out], initializer=[numpy_helper.from_array(W_3D, "W")])
    path = _save(graph, tmp_path / "o.onnx")
    msg = _refused("outputs: expected 'action'", path)
    assert "['act']" in msg


def test_act_rejects_wrong_observation_shape(tmp_path):
    p = OnnxPolicy(_write(tmp_path / "p.onnx", SC_3D))
    for bad in (np.zeros(4), np.zeros(1), np.zeros((1, 5)), np.array(["a"] * 5)):
        with pytest.raises(PolicyError, match=r"observation: expected .* shape \(5,\)"):
            p.act(bad)
    assert p.act([0.1, 0.2, 0.3, 0.4, 0.5]).shape == (3,)  # a list of numbers is fine


def test_garbage_manifest(tmp_path):
    path = _write(tmp_path / "p.onnx", SC_3D)
    manifest_path_for(path).write_text('{"sha256": ')
    _refused("is not valid JSON", path)
    manifest_path_for(path).write_text("[1, 2]")
    _refused("expected a JSON object, found list", path)
    manifest_path_for(path).write_text("{}")
    _refused("manifest has no sha256", path)


def test_tracker_kind_and_settings_come_from_the_metadata(tmp_path):
    legacy = OnnxPolicy(_write(tmp_path / "a.onnx", SC_3D))
    assert legacy.tracker_kind == "cv" and legacy.tracker_settings == {}
    ekf = OnnxPolicy(_write(tmp_path / "b.onnx", SC_3D, meta={
        "kfrl.tracker_kind": "pendulum_ekf",
        "kfrl.tracker_config": '{"accel_noise_m_s2": 0.03, "gate_chi2": null}',
        "kfrl.pendulum_ekf_config": '{"omega_init_rad_s": 0.675}',
    }))
    assert ekf.tracker_kind == "pendulum_ekf"
    assert ekf.tracker_settings == {"accel_noise_m_s2": 0.03, "gate_chi2": None}
    assert ekf.ekf_settings == {"omega_init_rad_s": 0.675}
    bad = _write(tmp_path / "c.onnx", SC_3D, meta={"kfrl.tracker_kind": "particle"})
    _refused("tracker kind: expected one of", bad)
    garbage = _write(tmp_path / "d.onnx", SC_3D, meta={"kfrl.tracker_config": "{not json"})
    _refused("kfrl.tracker_config: not valid JSON", garbage)


def test_self_test_refuses_a_model_nan_on_one_face_of_the_box(tmp_path):
    """action = tanh(obs W + b) + 0 * log(obs[0] + 1): finite inside the box, NaN where
    obs[0] = -1 (0 * -inf). The self-test's grid reaches that face; random inputs would not."""
    obs = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 5])
    consts = [helper.make_node("Constant", [], [k], value=helper.make_tensor(
        k, TensorProto.INT64, [1], [v])) for k, v in (("s", 0), ("e", 1), ("a", 1))]
    consts += [helper.make_node("Constant", [], [k], value=helper.make_tensor(
        k, TensorProto.FLOAT, [1], [v])) for k, v in (("one", 1.0), ("zero", 0.0))]
    nodes = [
        *consts,
        helper.make_node("MatMul", ["obs", "W"], ["h"]),
        helper.make_node("Add", ["h", "B"], ["z"]),
        helper.make_node("Tanh", ["z"], ["t"]),
        helper.make_node("Slice", ["obs", "s", "e", "a"], ["o0"]),
        helper.make_node("Add", ["o0", "one"], ["o1"]),
        helper.make_node("Log", ["o1"], ["lg"]),
        helper.make_node("Mul", ["lg", "zero"], ["poison"]),
        helper.make_node("Add", ["t", "poison"], ["action"]),
    ]
    graph = helper.make_graph(
        nodes, "edge_nan", [obs],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, 3])],
        initializer=[numpy_helper.from_array(W_3D, "W"), numpy_helper.from_array(B_3D, "B")])
    path = _save(graph, tmp_path / "edge.onnx")
    msg = _refused("self-test: non-finite action", path)
    assert "for observation [-1.0, -1.0, -1.0, -1.0, -1.0]" in msg and str(path) in msg


def test_self_test_refuses_a_move_index_out_of_range(tmp_path):
    obs = helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, 2])
    nodes = [helper.make_node("Constant", [], ["action"], value=helper.make_tensor(
        "m", TensorProto.INT64, [1], [4]))]  # four moves: 0..3
    graph = helper.make_graph(nodes, "bad_move", [obs],
                              [helper.make_tensor_value_info("action", TensorProto.INT64, [1])])
    path = _save(graph, tmp_path / "move.onnx", SC_2D)
    _refused(r"self-test: move index 4 \(expected 0\.\.3\)", path)
