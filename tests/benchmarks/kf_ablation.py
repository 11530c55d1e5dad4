"""The Kalman-filter ablation: what the policy is told about the gate, and what that is worth.

    python -m tests.benchmarks.kf_ablation [--episodes 500]

Random start, dynamic gates, 3D (3d-RSP_DG-continuous), PX4-like dynamics with randomisation, at
the course's default detection noise (sigma = 0.03 m + 0.01 per metre of range, 5 % dropout) and
at a high one (0.10 m + 0.03 per metre, 20 % dropout). Observations:

- ``truth``: the true gate centre at t + tau and its true velocity (a perfect predictor);
- ``kf (pendulum EKF)``: the pendulum EKF over the swing angle (known pivot), predicted to t + tau;
- ``kf (CV)``: the constant-velocity Kalman filter (the thesis' standard KF), predicted to t + tau;
- ``raw``: the latest detection, no filter, no prediction.

Two policies fly each: "fly at the observation" (action = obs[:3], no learning: its success
measures the information, not a controller) and the bundled ONNX policy through ``OnnxPolicy``
(trained on the pendulum-EKF observation at the default noise). Same seeds in every cell.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np

from onboard.contract import MAX_EPISODE_STEPS
from onboard.policy import OnnxPolicy
from training.envs.vec_env import GatesVecEnv

BUNDLED = Path(__file__).resolve().parents[2] / "onboard" / "data" / "policy.onnx"
NOISE = {
    "default": {},
    "high": {"detection_noise_m": 0.10, "detection_noise_per_m": 0.03, "detection_dropout": 0.2},
}
OBSERVATIONS = (
    ("truth", {"observation": "truth"}),
    ("kf (pendulum EKF)", {"observation": "kf", "tracker_kind": "pendulum_ekf"}),
    ("kf (CV)", {"observation": "kf", "tracker_kind": "cv"}),
    ("raw", {"observation": "raw"}),
)


def success_rate(act: Callable[[np.ndarray], np.ndarray], episodes: int, seed: int,
                 **env_kwargs: object) -> float:
    """Success over the first episode of each of ``episodes`` copies."""
    env = GatesVecEnv(episodes, **env_kwargs)  # type: ignore[arg-type]
    env.seed(seed)
    obs = env.reset()
    finished = np.zeros(episodes, dtype=bool)
    success = np.zeros(episodes, dtype=bool)
    for _ in range(MAX_EPISODE_STEPS):
        obs, _, done, infos = env.step(act(obs))
        for i in np.flatnonzero(done & ~finished):
            finished[i] = True
            success[i] = bool(infos[i].get("success"))
        if finished.all():
            break
    return float(success.mean())


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=20_000)
    ap.add_argument("--model", type=Path, default=BUNDLED)
    args = ap.parse_args(argv)
    policy = OnnxPolicy(args.model)

    def fly_at_observation(obs: np.ndarray) -> np.ndarray:
        return obs[:, :3].copy()

    def bundled(obs: np.ndarray) -> np.ndarray:
        return np.stack([policy.act(o) for o in obs])

    print(f"3d-RSP_DG-continuous, {args.episodes} episodes per cell, seeds from {args.seed}; "
          f"bundled policy {args.model.name} (trained on {policy.tracker_kind})\n")
    print("| observation | noise | fly at the observation | bundled policy |")
    print("|---|---|---|---|")
    for noise, nk in NOISE.items():
        for name, ok in OBSERVATIONS:
            kw = {**nk, **ok}
            a = success_rate(fly_at_observation, args.episodes, args.seed, **kw)
            b = success_rate(bundled, args.episodes, args.seed, **kw)
            print(f"| {name} | {noise} | {a:.3f} | {b:.3f} |", flush=True)


if __name__ == "__main__":
    main()
