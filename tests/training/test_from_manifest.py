"""Provenance: kfrl-export records the training run in the manifest, and
``kfrl-train --from-manifest`` trains the same run again from it."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from onboard.policy import OnnxPolicy, manifest_path_for
from training import export
from training.cli import train_main
from training.provenance import REPO_ROOT, ProvenanceError, train_args_from_manifest
from training.train import TrainConfig, train_one

SCENARIO = "3d-RSP_DG-continuous"
#: What may differ between a run and its reproduction: where it went and what it measured.
RUN_SPECIFIC = ("run_id", "result")


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    """A tiny real run (ω range included), exported: (run_dir, policy.onnx)."""
    out = tmp_path_factory.mktemp("runs")
    cfg = TrainConfig(algo="ppo", scenario=SCENARIO, steps=128, n_envs=2, out=str(out),
                      net_arch=(16, 16), progress_bar=False, tensorboard=False,
                      tracker_kind="pendulum_ekf", omega_range_rad_s=(0.45, 2.2), seed=(3,),
                      run_id="tiny")
    run_dir = train_one(cfg, seed=3).run_dir
    onnx_path = out / "policy.onnx"
    assert export.main([str(run_dir), "-o", str(onnx_path), "--n-random-obs", "200",
                        "--n-env-obs", "50"]) == 0
    return run_dir, onnx_path


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True, text=True,
                          check=True).stdout


def test_manifest_records_the_training_run(exported):
    run_dir, onnx_path = exported
    manifest = json.loads(manifest_path_for(onnx_path).read_text())
    conf = json.loads((run_dir / "config.json").read_text())
    rec = manifest["training"]
    assert rec["config"] == conf  # the whole resolved config, result included
    assert rec["config"]["env_kwargs"]["omega_range_rad_s"] == [0.45, 2.2]
    assert rec["seed"] == 3 and rec["seeds"] == [3]
    assert rec["wall_time_s"] == conf["result"]["wall_time_s"] > 0
    assert rec["git"]["commit"] == _git("rev-parse", "HEAD").strip()
    assert rec["git"]["dirty"] == bool(_git("status", "--porcelain").strip())
    import onnx
    import stable_baselines3
    import torch

    for versions in (rec["versions"], manifest["export"]["versions"]):
        assert versions["torch"] == torch.__version__
        assert versions["stable_baselines3"] == stable_baselines3.__version__
        assert {"numpy", "gymnasium"} <= set(versions)
    assert manifest["export"]["versions"]["onnx"] == onnx.__version__
    assert manifest["export"]["model"] == str(run_dir / "model.zip")
    # The daemon's check reads its own keys only: the extra entries do not break loading.
    policy = OnnxPolicy(onnx_path)
    assert policy.manifest["training"]["run_id"] == "tiny"
    assert policy.tracker_kind == "pendulum_ekf"


def test_from_manifest_trains_the_same_run_again(exported, tmp_path):
    run_dir, onnx_path = exported
    out = tmp_path / "repro"
    assert train_main(["--from-manifest", str(manifest_path_for(onnx_path)), "--out", str(out)]) == 0
    orig = json.loads((run_dir / "config.json").read_text())
    repro = json.loads((out / "tiny_repro" / "config.json").read_text())
    assert repro["run_id"] == "tiny_repro"
    for key in set(orig) | set(repro):
        if key in RUN_SPECIFIC:
            continue
        if key == "train_args":
            strip = {"run_id", "out"}
            assert ({k: v for k, v in repro[key].items() if k not in strip}
                    == {k: v for k, v in orig[key].items() if k not in strip})
        else:
            assert repro[key] == orig[key], key
    # Same config, same seed, one torch thread on the CPU: the same trained weights.
    a = _policy_params(run_dir / "model.zip")
    b = _policy_params(out / "tiny_repro" / "model.zip")
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def _policy_params(zip_path: Path) -> dict[str, np.ndarray]:
    from stable_baselines3 import PPO

    model = PPO.load(str(zip_path), device="cpu")
    return {k: v.numpy().copy() for k, v in model.policy.state_dict().items()}


def test_flags_override_the_manifest(exported, tmp_path):
    _, onnx_path = exported
    args = train_args_from_manifest(manifest_path_for(onnx_path))
    assert args["seed"] == (3,) and args["omega_range_rad_s"] == (0.45, 2.2)
    assert args["net_arch"] == (16, 16) and args["tracker_kind"] == "pendulum_ekf"
    assert TrainConfig(**args).steps == 128
    out = tmp_path / "o"
    assert train_main(["--from-manifest", str(manifest_path_for(onnx_path)), "--out", str(out),
                       "--steps", "64", "--run-id", "other"]) == 0
    conf = json.loads((out / "other" / "config.json").read_text())
    assert conf["budget"]["steps"] == 64 and conf["run_id"] == "other"
    assert conf["env_kwargs"]["omega_range_rad_s"] == [0.45, 2.2]


def test_a_manifest_without_a_training_config_is_refused(tmp_path, capsys):
    # A manifest as kfrl-export wrote them before the training record (the bundled policy's).
    bundled = json.loads((REPO_ROOT / "onboard" / "data" / "policy.onnx.manifest.json")
                         .read_text())
    bundled.pop("training", None)
    old = tmp_path / "old.manifest.json"
    old.write_text(json.dumps(bundled))
    out = tmp_path / "runs"
    assert train_main(["--from-manifest", str(old), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "kfrl-train:" in err and "no training config" in err
    assert not out.exists()  # nothing was trained
    with pytest.raises(ProvenanceError, match="cannot read"):
        train_args_from_manifest(tmp_path / "missing.json")
    odd = tmp_path / "odd.json"
    odd.write_text(json.dumps({"training": {"format": "kfrl-training-record/1",
                                            "config": {"train_args": {"warp": 9}, "seed": 0,
                                                       "run_id": "x"}}}))
    with pytest.raises(ProvenanceError, match="does not know: warp"):
        train_args_from_manifest(odd)


def test_a_bare_checkpoint_export_has_no_training_record(exported, tmp_path):
    run_dir, _ = exported
    bare = tmp_path / "model.zip"
    bare.write_bytes((run_dir / "model.zip").read_bytes())
    out = tmp_path / "bare.onnx"
    assert export.main([str(bare), "-o", str(out), "--scenario", SCENARIO, "--algo", "ppo",
                        "--n-random-obs", "100", "--n-env-obs", "20"]) == 0
    manifest = json.loads(manifest_path_for(out).read_text())
    assert "training" not in manifest and manifest["export"]["git"]["commit"]
    with pytest.raises(ProvenanceError, match="no training config"):
        train_args_from_manifest(manifest_path_for(out))
