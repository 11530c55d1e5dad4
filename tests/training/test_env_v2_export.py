"""A tiny vecppo run on random courses (contract v2): config, held-out evaluation on random
courses and on a bundled course, and an export with contract-v2 metadata whose parity runs on
the v2 env."""

from __future__ import annotations

import json

import numpy as np
import onnx
import onnxruntime as ort
import torch as th
from stable_baselines3 import PPO

from onboard import contract_v2
from training.cli import train_main
from training.evaluate import EvalConfig, run_eval
from training.export import main as export_main


def test_tiny_vecppo_run_on_random_courses_exports_v2_metadata(tmp_path):
    argv = ["--algo", "vecppo", "--course", "random", "--steps", "2048", "--n-envs", "32",
            "--seed", "0", "--out", str(tmp_path), "--no-progress-bar", "--no-tensorboard"]
    assert train_main(argv) == 0
    (run_dir,) = list(tmp_path.iterdir())
    conf = json.loads((run_dir / "config.json").read_text())
    assert conf["env_kwargs"]["course"] == "random"
    assert run_dir.name.endswith("_random_vecppo_kf_s0")

    res = run_eval(EvalConfig(source=str(run_dir), episodes=4))
    assert res["env_kwargs"]["course_seeds"] == "heldout"
    assert len(res["metrics"]["gate_pass_rates"]) == 6  # random courses: up to six gates
    slalom = run_eval(EvalConfig(source=str(run_dir), episodes=2, course="slalom",
                                 json_out=str(tmp_path / "slalom.json")))
    assert len(slalom["metrics"]["gate_pass_rates"]) == 5

    out = tmp_path / "policy_v2.onnx"
    assert export_main([str(run_dir), "-o", str(out), "--n-random-obs", "200",
                        "--n-env-obs", "50"]) == 0
    meta = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    for key, value in contract_v2.metadata("3d-RSP_DG-continuous", "random").items():
        assert meta[key] == value, key
    assert meta["kfrl.contract_version"] == "kfrl-contract/2"
    assert meta["kfrl.tracker_kind"] == "pendulum_ekf"
    manifest = json.loads((tmp_path / "policy_v2.onnx.manifest.json").read_text())
    assert manifest["parity"]["ok"] and manifest["parity"]["env"]["n"] == 50
    assert manifest["metadata"]["kfrl.contract_version"] == "kfrl-contract/2"

    # The file computes what the checkpoint does on a 13-dim observation.
    model = PPO.load(str(run_dir / "model.zip"), device="cpu")
    obs = np.random.default_rng(0).uniform(-1, 1, (5, contract_v2.OBS_DIM)).astype(np.float32)
    with th.no_grad():
        want = model.policy.get_distribution(th.as_tensor(obs)).distribution.mean.numpy()
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = np.concatenate([sess.run(None, {"obs": o[None]})[0] for o in obs])
    np.testing.assert_allclose(got, np.clip(want, -1, 1), atol=1e-5)
