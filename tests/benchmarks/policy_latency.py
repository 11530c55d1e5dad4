"""Benchmark: one-observation policy latency, OnnxPolicy.act vs bare onnxruntime vs torch eager.

    .venv/bin/python tests/benchmarks/policy_latency.py [--rounds 300] [--calls 40]

The graph is a SAC actor obs 5 -> 128 -> 128 -> 3 (the thesis' 3D size), exported with
kfrl-export. Variants are interleaved in blocks, in a shuffled order each round, so drift on the
shared machine hits all of them alike. Every call is timed on its own (perf_counter_ns).
Prints a Markdown table; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import stable_baselines3 as sb3
import torch
from gymnasium import spaces

from onboard.contract import Scenario
from onboard.policy import OnnxPolicy
from training import export
from training.export_graph import build_module

SCENARIO = Scenario("3d", "dynamic", "random", "continuous")


class _SpacesOnly(gym.Env):
    """Just the contract's spaces: the benchmark never steps it."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (SCENARIO.obs_dim,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (SCENARIO.act_dim,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(SCENARIO.obs_dim, np.float32), {}

    def step(self, action):
        return np.zeros(SCENARIO.obs_dim, np.float32), 0.0, False, True, {}


def _build(tmp: Path) -> tuple[Path, torch.nn.Module, object]:
    model = sb3.SAC("MlpPolicy", _SpacesOnly(), policy_kwargs={"net_arch": [128, 128]},
                    device="cpu", seed=0)
    run = tmp / "run"
    run.mkdir()
    model.save(run / "model.zip")
    (run / "config.json").write_text(json.dumps(
        {"algo": "sac", "scenario": SCENARIO.name, "run_id": "bench"}))
    out = tmp / "policy.onnx"
    if export.main([str(run), "-o", str(out), "--n-env-obs", "0", "--n-random-obs", "2000"]):
        raise SystemExit("export failed")
    cfg = export.resolve_source(run, out)
    module, _ = build_module(export.load_model(cfg.model_zip, "sac"), "sac", cfg.scenario,
                             cfg.model_zip)
    return out, module, model


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=300)
    ap.add_argument("--calls", type=int, default=40, help="calls per variant per round")
    args = ap.parse_args()
    torch.set_num_threads(1)

    with tempfile.TemporaryDirectory() as d:
        path, module, sb3_model = _build(Path(d))
        policy = OnnxPolicy(path)  # verified against the manifest kfrl-export wrote
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

        rng = np.random.default_rng(0)
        obs_pool = rng.uniform(-1, 1, (256, SCENARIO.obs_dim)).astype(np.float32)

        def bare(o: np.ndarray) -> object:
            return sess.run(["action"], {"obs": o.reshape(1, -1)})[0][0]

        actor = sb3_model.policy.actor

        def eager(o: np.ndarray) -> object:
            # SB3's own actor module; our action Box is [-1, 1], so no rescaling is needed.
            with torch.inference_mode():
                return actor(torch.from_numpy(o).reshape(1, -1), deterministic=True)[0].numpy()

        def eager_export(o: np.ndarray) -> object:
            with torch.inference_mode():
                return module(torch.from_numpy(o).reshape(1, -1))[0].numpy()

        def predict(o: np.ndarray) -> object:
            return sb3_model.predict(o, deterministic=True)[0]

        # Sanity: all variants compute the same thing before we time them.
        for o in obs_pool[:20]:
            ref = policy.act(o)
            for f in (bare, eager, eager_export, predict):
                np.testing.assert_allclose(np.asarray(f(o)), ref, atol=1e-5)

        variants: dict[str, Callable[[np.ndarray], object]] = {
            "OnnxPolicy.act (IO binding)": policy.act,
            "bare InferenceSession.run": bare,
            "torch eager (SB3 actor, inference_mode)": eager,
            "torch eager (exported wrapper module)": eager_export,
            "SB3 model.predict": predict,
        }
        times: dict[str, list[int]] = {k: [] for k in variants}
        names = list(variants)
        for r in range(args.rounds):
            rng.shuffle(names)
            for name in names:
                f = variants[name]
                # predict is ~30x slower: fewer calls keep the run short, samples stay many.
                n = max(2, args.calls // 8) if name == "SB3 model.predict" else args.calls
                t = times[name]
                for i in range(n):
                    o = obs_pool[(r * n + i) % len(obs_pool)]
                    t0 = time.perf_counter_ns()
                    f(o)
                    t.append(time.perf_counter_ns() - t0)

    bare_med = float(np.median(times["bare InferenceSession.run"]))
    eager_med = float(np.median(times["torch eager (SB3 actor, inference_mode)"]))
    print(f"obs {SCENARIO.obs_dim} -> 128x128 -> {SCENARIO.act_dim}, 1 thread, "
          f"{args.rounds} interleaved rounds\n")
    print("| variant | calls | median µs | p99 µs | median / bare ORT | torch eager / variant |")
    print("|---|---|---|---|---|---|")
    for name, t in times.items():
        a = np.asarray(t) / 1e3
        med, p99 = float(np.median(a)), float(np.percentile(a, 99))
        print(f"| {name} | {a.size} | {med:.1f} | {p99:.1f} | {med * 1e3 / bare_med:.2f}x | "
              f"{eager_med / (med * 1e3):.1f}x |")


if __name__ == "__main__":
    main()
