"""The "pursuit" baseline policy as an ONNX file (tests and benchmarks only: needs ``onnx``).

action = obs[0:n]: fly at the predicted gate centre. ``onboard/data/pursuit.onnx`` was written
by this function; the demo flies it when no trained policy is bundled.
"""

from __future__ import annotations

from pathlib import Path

from onboard import contract
from onboard.policy import write_manifest


# The band of obs[0] (gate x minus drone x, / POS_SCALE_M) where ``nan="band"`` outputs NaN:
# 2-5 m before a gate, reached only in flight (the default course's gate 1 is 8 m from the start),
# and away from every point of OnnxPolicy's load-time self-test ({-1, 0, 1}^obs_dim).
NAN_BAND_OBS0 = (0.10, 0.25)


def build_pursuit_onnx(
    path: Path, scenario: str = "3d-RSP_DG-continuous", nan: str | None = None
) -> Path:
    """A policy whose action is obs[0:n]. For tests: ``nan="always"`` makes every output NaN,
    which OnnxPolicy's self-test refuses at load; ``nan="band"`` outputs NaN only while obs[0]
    is inside ``NAN_BAND_OBS0``, which passes the self-test and fails in flight."""
    import onnx
    from onnx import TensorProto, helper

    sc = contract.Scenario.from_name(scenario)
    n = sc.n_dims
    nodes = [
        helper.make_node("Constant", [], ["starts"], value=helper.make_tensor(
            "s", TensorProto.INT64, [1], [0])),
        helper.make_node("Constant", [], ["ends"], value=helper.make_tensor(
            "e", TensorProto.INT64, [1], [n])),
        helper.make_node("Constant", [], ["axes"], value=helper.make_tensor(
            "a", TensorProto.INT64, [1], [1])),
        helper.make_node("Slice", ["obs", "starts", "ends", "axes"],
                         ["sliced" if nan else "action"]),
    ]
    if nan not in (None, "always", "band"):
        raise ValueError(f"nan: expected None, 'always' or 'band', got {nan!r}")

    def const(name: str, value: float) -> onnx.NodeProto:
        return helper.make_node("Constant", [], [name], value=helper.make_tensor(
            name, TensorProto.FLOAT, [1], [value]))

    if nan == "always":
        nodes += [const("nanv", float("nan")), helper.make_node("Add", ["sliced", "nanv"],
                                                                ["action"])]
    elif nan == "band":
        lo, hi = NAN_BAND_OBS0
        nodes += [
            const("lo", lo), const("hi", hi), const("nanv", float("nan")), const("zero", 0.0),
            helper.make_node("Constant", [], ["one"], value=helper.make_tensor(
                "o", TensorProto.INT64, [1], [1])),
            helper.make_node("Slice", ["obs", "starts", "one", "axes"], ["obs0"]),
            helper.make_node("Greater", ["obs0", "lo"], ["above"]),
            helper.make_node("Less", ["obs0", "hi"], ["below"]),
            helper.make_node("And", ["above", "below"], ["inside"]),
            helper.make_node("Where", ["inside", "nanv", "zero"], ["poison"]),
            helper.make_node("Add", ["sliced", "poison"], ["action"]),
        ]
    graph = helper.make_graph(
        nodes, "pursuit",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, sc.obs_dim])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, n])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = contract.metadata(sc)
    for k, v in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(model.SerializeToString())
    write_manifest(path, meta, {"kind": "pursuit" if nan is None else f"pursuit-nan-{nan}"})
    return path


def build_pursuit_v2_onnx(path: Path, meta: dict[str, str] | None = None) -> Path:
    """A kfrl-contract/2 pursuit policy: action = obs[0:3], i.e. fly at the target's predicted
    centre in its gate frame (the NED command is then along R R^T rel = rel). ``meta`` overrides
    metadata entries (a wrong one must be refused)."""
    import onnx
    from onnx import TensorProto, helper

    from onboard import contract_v2

    def ints(name: str, v: int) -> onnx.NodeProto:
        return helper.make_node("Constant", [], [name], value=helper.make_tensor(
            name, TensorProto.INT64, [1], [v]))

    nodes = [ints("starts", 0), ints("ends", 3), ints("axes", 1),
             helper.make_node("Slice", ["obs", "starts", "ends", "axes"], ["action"])]
    graph = helper.make_graph(
        nodes, "pursuit_v2",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, contract_v2.OBS_DIM])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [1, contract_v2.ACT_DIM])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    md = {**contract_v2.metadata("3d-pursuit-continuous", "any"), **(meta or {})}
    for k, v in md.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.checker.check_model(model)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(model.SerializeToString())
    write_manifest(path, md, {"kind": "pursuit-v2"})
    return path
