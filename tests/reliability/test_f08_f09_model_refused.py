"""F8 (model missing, truncated, byte-flipped) and F9 (wrong shape, dtype, contract version):
the daemon refuses at load, before any link is opened, naming the file and the check."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from onboard import contract, daemon
from onboard.config import load_config
from onboard.policy import manifest_path_for, write_manifest


def _refused(model: Path) -> tuple[int, str, daemon.Daemon]:
    cfg = replace(load_config(None), model_path=model)
    d = daemon.Daemon(cfg, log_dir=model.parent / "log")
    try:
        d.load()
    except daemon.FlightAbort as e:
        return e.code, e.reason, d
    raise AssertionError(f"{model} was accepted")


def _copy(src: Path, dst: Path, data: bytes | None = None) -> Path:
    dst.write_bytes(src.read_bytes() if data is None else data)
    manifest_path_for(dst).write_bytes(manifest_path_for(src).read_bytes())
    return dst


@pytest.mark.parametrize("damage", ["missing", "truncated", "byte_flipped", "no_manifest"])
def test_F08_model_damaged(tmp_path: Path, model_paths, damage: str) -> None:
    src = model_paths["pursuit"]
    data = src.read_bytes()
    bad = tmp_path / f"{damage}.onnx"
    if damage == "missing":
        manifest_path_for(bad).write_bytes(manifest_path_for(src).read_bytes())
    elif damage == "truncated":
        _copy(src, bad, data[: len(data) // 2])
    elif damage == "byte_flipped":
        flipped = bytearray(data)
        flipped[len(data) // 3] ^= 0xFF
        _copy(src, bad, bytes(flipped))
    else:
        bad.write_bytes(data)
    code, reason, d = _refused(bad)
    assert code == daemon.EXIT_CONFIG
    assert str(bad) in reason  # names the file
    expect = {"missing": "not found", "truncated": "size mismatch",
              "byte_flipped": "sha256 mismatch", "no_manifest": "manifest"}[damage]
    assert expect in reason, reason
    assert d.vehicle is None  # never got as far as a link, let alone arming
    # The same through run(): exit 2 and the reason, no flight log of a flight.
    cfg = replace(load_config(None), model_path=bad)
    code2, d2 = daemon.run(cfg, log_dir=tmp_path / "log2")
    assert code2 == daemon.EXIT_CONFIG and d2.vehicle is None and str(bad) in d2.exit_reason


def _model(path: Path, *, obs_dim: int | None = None, act_dim: int | None = None,
           dtype: int | None = None, meta: dict[str, str] | None = None) -> Path:
    """A pass-through model with chosen I/O and metadata, and a matching manifest (so only
    the contract/signature checks can refuse it)."""
    import onnx
    from onnx import TensorProto, helper

    sc = contract.Scenario.from_name("3d-RSP_DG-continuous")
    n_in, n_out = obs_dim or sc.obs_dim, act_dim or sc.n_dims
    dt = dtype or TensorProto.FLOAT
    nodes = [helper.make_node("Constant", [], [k], value=helper.make_tensor(
        k, TensorProto.INT64, [1], [v])) for k, v in (("s", 0), ("e", n_out), ("a", 1))]
    nodes.append(helper.make_node("Slice", ["obs", "s", "e", "a"], ["action"]))
    graph = helper.make_graph(nodes, "probe", [helper.make_tensor_value_info("obs", dt, [1, n_in])],
                              [helper.make_tensor_value_info("action", dt, [1, n_out])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    md = {**contract.metadata(sc), **(meta or {})}
    for k, v in md.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    path.write_bytes(model.SerializeToString())
    write_manifest(path, md, {"kind": "probe"})
    return path


def test_F09_model_wrong_signature(tmp_path: Path) -> None:
    pytest.importorskip("onnx")
    from onnx import TensorProto

    sc = contract.Scenario.from_name("3d-RSP_DG-continuous")
    cases = {
        "obs_shape": (_model(tmp_path / "obs.onnx", obs_dim=sc.obs_dim + 1),
                      [f"expected [1, {sc.obs_dim}]", f"found [1, {sc.obs_dim + 1}]"]),
        "act_shape": (_model(tmp_path / "act.onnx", act_dim=sc.n_dims - 1),
                      [f"expected [1, {sc.n_dims}]", f"found [1, {sc.n_dims - 1}]"]),
        "dtype": (_model(tmp_path / "f64.onnx", dtype=TensorProto.DOUBLE),
                  ["expected tensor(float)", "found tensor(double)"]),
        "contract": (_model(tmp_path / "ver.onnx", meta={"kfrl.contract_version": "0.0-old"}),
                     [f"expected {contract.CONTRACT_VERSION!r}", "found '0.0-old'"]),
    }
    for name, (path, wants) in cases.items():
        code, reason, d = _refused(path)
        assert code == daemon.EXIT_CONFIG, name
        assert str(path) in reason, (name, reason)
        for w in wants:
            assert w in reason, (name, reason)
        assert d.vehicle is None
    # The control: the same builder with nothing changed is accepted (the cases above are
    # refused for their change, not for the builder).
    ok = _model(tmp_path / "ok.onnx")
    d = daemon.Daemon(replace(load_config(None), model_path=ok))
    d.load()
    assert json.loads(manifest_path_for(ok).read_text())["sha256"] == d.setup.policy.sha256


def test_F10_model_that_outputs_nan_everywhere_is_refused_at_load(tmp_path: Path,
                                                                 model_paths) -> None:
    """A policy with non-finite actions on the load-time self-test never flies: refused like a
    damaged file (exit 2, before any link), so ``--check`` finds it on the ground."""
    bad = model_paths["nan_always"]
    code, reason, d = _refused(bad)
    assert code == daemon.EXIT_CONFIG
    assert str(bad) in reason and "self-test: non-finite action" in reason, reason
    assert d.vehicle is None
    cfg = replace(load_config(None), model_path=bad)
    assert daemon.check(cfg)[0] == daemon.EXIT_CONFIG
