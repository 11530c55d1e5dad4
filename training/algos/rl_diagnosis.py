"""Why from-scratch RL learned nothing: policy statistics on the real env (docs/training.md).

    python -m training.algos.rl_diagnosis [--episodes 500] [--scenario 3d-FSP_SG-continuous]

Flies hand-written and random policies on ``GatesVecEnv`` (default PX4-like, randomised
vehicle, Kalman observation) and prints, per policy: success, mean episode length, how episodes
end, the mean undiscounted and discounted (gamma 0.99) return, and the size of the observation's
lateral components in the last metre before a gate. Also prints what a freshly initialised SB3
PPO actor commands: the norm of its mean against its exploration noise.
"""

from __future__ import annotations

import argparse
from collections import Counter
from collections.abc import Callable

import numpy as np

from onboard.contract import Scenario
from training.envs import GatesVecEnv

Policy = Callable[[np.ndarray, np.random.Generator], np.ndarray]
GAMMA = 0.99


def _unit(o: np.ndarray) -> np.ndarray:
    p = o[:, :3]
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def policies() -> dict[str, Policy]:
    """The probes: random N(0, 1) actions (an untrained Gaussian actor with log_std 0 and a
    mean near 0), "fly at the observation", and that with Gaussian noise added to its unit
    direction (exploration noise against the vehicle's lag)."""
    out: dict[str, Policy] = {"random N(0, 1)": lambda o, rng: rng.standard_normal((len(o), 3))}
    out["fly at observation"] = lambda o, rng: _unit(o)
    for sigma in (0.3, 0.6, 1.0):
        out[f"fly at observation + N(0, {sigma})"] = (
            lambda o, rng, s=sigma: _unit(o) + s * rng.standard_normal((len(o), 3))
        )
    return out


def fly(policy: Policy, scenario: Scenario, episodes: int, seed: int) -> dict[str, object]:
    """One episode per copy; statistics of how they went."""
    env = GatesVecEnv(num_envs=episodes, dims="3d", gates=scenario.gates, start=scenario.start)
    env.seed(seed)
    obs = env.reset()
    rng = np.random.default_rng(seed)
    live = np.ones(episodes, dtype=bool)
    steps = np.zeros(episodes, dtype=np.int64)
    ret, disc = np.zeros(episodes), np.zeros(episodes)
    ends: Counter[str] = Counter()
    lateral: list[float] = []
    while live.any():
        near = np.linalg.norm(obs[:, :3], axis=1) * 20.0 < 1.0
        lateral.extend(np.abs(obs[near & live, 1:3]).ravel().tolist())
        obs, r, done, infos = env.step(policy(obs, rng))
        ret[live] += r[live]
        disc[live] += GAMMA ** steps[live] * r[live]
        steps[live] += 1
        for i in np.flatnonzero(done & live):
            info = infos[i]
            ends[info["collision"] or ("success" if info["success"] else "time limit")] += 1
            live[i] = False
    return {"success": ends["success"] / episodes, "steps": float(steps.mean()),
            "ends": dict(ends), "return": float(ret.mean()), "disc_return": float(disc.mean()),
            "lateral_obs_last_m": float(np.mean(lateral)) if lateral else float("nan")}


def untrained_actor(scenario: Scenario, seed: int) -> tuple[float, float]:
    """(norm of a fresh SB3 PPO actor's mean at the start observation, its noise std)."""
    import torch as th
    from stable_baselines3 import PPO

    env = GatesVecEnv(num_envs=1, dims="3d", gates=scenario.gates, start=scenario.start)
    env.seed(seed)
    obs = env.reset()
    model = PPO("MlpPolicy", env, seed=seed, device="cpu")
    with th.no_grad():
        dist = model.policy.get_distribution(th.as_tensor(obs))
        mean = dist.distribution.mean.numpy()
    return float(np.linalg.norm(mean)), float(model.policy.log_std.detach().exp().mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="3d-FSP_SG-continuous")
    p.add_argument("--episodes", type=int, default=500)
    p.add_argument("--seed", type=int, default=10_000)
    args = p.parse_args()
    sc = Scenario.from_name(args.scenario)
    print(f"{sc.name}, {args.episodes} episodes, px4 randomised, kf observation")
    print("| policy | success | steps | ends | return | return (gamma 0.99) | "
          "lateral obs, last metre |")
    print("|---|---|---|---|---|---|---|")
    for name, pol in policies().items():
        s = fly(pol, sc, args.episodes, args.seed)
        ends = ", ".join(f"{k} {v}" for k, v in sorted(s["ends"].items()))  # type: ignore[attr-defined]
        print(f"| {name} | {s['success']:.3f} | {s['steps']:.0f} | {ends} | {s['return']:.1f} "
              f"| {s['disc_return']:.1f} | {s['lateral_obs_last_m']:.4f} |")
    norm, std = untrained_actor(sc, args.seed)
    print(f"untrained SB3 PPO actor: |mean| {norm:.3f} at the start, noise std {std:.2f}")


if __name__ == "__main__":
    main()
