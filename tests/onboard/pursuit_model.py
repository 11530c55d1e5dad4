"""The "pursuit" baseline policy as an ONNX file (tests and benchmarks only: needs ``onnx``).

action = obs[0:n]: fly at the predicted gate centre. ``onboard/data/pursuit.onnx`` was written
by this function; the demo flies it when no trained policy is bundled.
"""

from __future__ import annotations

from pathlib import Path

from onboard import contract
from onboard.policy import write_manifest


def build_pursuit_onnx(
    path: Path, scenario: str = "3d-RSP_DG-continuous", nan: bool = False
) -> Path:
    """A policy whose action is obs[0:n]; ``nan=True`` makes every output NaN (for tests)."""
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
    if nan:
        nodes += [
            helper.make_node("Constant", [], ["nanv"], value=helper.make_tensor(
                "n", TensorProto.FLOAT, [1], [float("nan")])),
            helper.make_node("Add", ["sliced", "nanv"], ["action"]),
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
    write_manifest(path, meta, {"kind": "pursuit-nan" if nan else "pursuit"})
    return path
