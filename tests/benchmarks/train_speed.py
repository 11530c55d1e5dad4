"""Wall time to 95 % held-out success on random-start dynamic gates (3d-RSP_DG-continuous).

    nice -n 10 .venv/bin/python -m tests.benchmarks.train_speed [--algos sac ppo] [--budget 3e6]

Each algorithm trains with one torch thread; every ``--eval-every`` environment steps the
deterministic policy flies ``--eval-episodes`` held-out episodes (seeds 10**6 + k, disjoint from
training) and training stops once the success rate reaches ``--target``. Printed beside the
thesis' per-episode elapsed times for RSP_DG (Table 5.2), with our own mean wall time per
training episode. Each algorithm trains with its recipe (``ALGO_ARGS``), which starts with a
DAgger warm start from the scripted oracle (training/pretrain.py); the warm start's time is
included in the wall time, and the held-out evaluation runs once before the first RL step too.
``--dagger-steps 0`` times the same algorithms from scratch.

    nice -n 10 .venv/bin/python -m tests.benchmarks.train_speed --from-scratch \
        [--algos vecppo ppo sac] [--budget 3e6] [--seed 0]

times every algorithm from scratch with its registry defaults (issue 11): env-steps/s of the
learning loop alone (wall, and per CPU second, which a shared machine's load does not change),
wall time from the start (model construction included, evaluations excluded) to 95 % and 97 %
held-out success, and the final model's held-out success on ``--final-episodes`` episodes.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from onboard.contract import Scenario
from training.algos.registry import ALGOS, load_model
from training.evaluate import EVAL_SEED_BASE, run_episodes, summarise
from training.report import read_episodes
from training.thesis_results import thesis_row
from training.train import TrainConfig, env_kwargs_for, train_one

SCENARIO = "3d-RSP_DG-continuous"

#: The settings each algorithm is timed with: the recipes of scripts/results_tables.sh (small
#: networks, pendulum-EKF observation, DAgger warm start; SAC holds its actor for 10k steps and
#: keeps a behaviour-cloning term, training/pretrain.py says why).
ALGO_ARGS: dict[str, dict[str, Any]] = {
    "ppo": {"hparams": "thesis", "n_envs": 16, "net_arch": (64, 64),
            "tracker_kind": "pendulum_ekf", "dagger_steps": 300_000, "hparam": (
        "n_steps=256", "batch_size=1024", "n_epochs=10", "learning_rate=1e-4", "clip_range=0.1",
        "gae_lambda=0.95", "ent_coef=0.0", "target_kl=0.02", "clip_range_vf=null",
        'policy_kwargs={"log_std_init": -1.5}')},
    "sac": {"hparams": "thesis", "n_envs": 8, "net_arch": (64, 64),
            "tracker_kind": "pendulum_ekf", "dagger_steps": 300_000, "actor_warmup_steps": 10_000,
            "bc_weight": 1000.0, "hparam": (
        "learning_rate=3e-4", "buffer_size=300000", "batch_size=256", "gradient_steps=2",
        "learning_starts=0", "ent_coef=0.0005")},
}


class StopAtSuccess(BaseCallback):
    """Held-out evaluation every ``every`` steps; stops training at ``target`` success."""

    def __init__(self, every: int, episodes: int, target: float, env_kwargs: dict[str, Any],
                 t0: float) -> None:
        super().__init__()
        self.every, self.episodes, self.target = every, episodes, target
        self.env_kwargs, self.t0 = env_kwargs, t0
        self.next_eval = every
        self.history: list[tuple[int, float, float]] = []  # (steps, wall s, success)
        self.reached: tuple[int, float, float] | None = None

    def _evaluate(self) -> bool:
        def act(obs):
            return self.model.predict(obs, deterministic=True)[0]

        eval_t0 = time.perf_counter()
        ep = run_episodes(act, Scenario.from_name(SCENARIO), self.env_kwargs, self.episodes,
                          EVAL_SEED_BASE)
        # The evaluation's own time is not training time: shift the clock by it.
        self.t0 += time.perf_counter() - eval_t0
        success = summarise(ep, 2)["success_rate"]
        row = (self.num_timesteps, time.perf_counter() - self.t0, success)
        self.history.append(row)
        print(f"  {self.num_timesteps:>9d} steps {row[1]:7.1f} s  held-out success {success:.3f}",
              flush=True)
        if success >= self.target:
            self.reached = row
            return False
        return True

    def _on_training_start(self) -> None:
        # A warm-started actor may already be good enough: look before the first RL step.
        self._keep_going = self._evaluate()

    def _on_step(self) -> bool:
        if not self._keep_going:
            return False
        if self.num_timesteps >= self.next_eval:
            self.next_eval += self.every
            return self._evaluate()
        return True


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", nargs="+", default=["sac", "ppo"], choices=sorted(ALGO_ARGS))
    p.add_argument("--budget", type=float, default=3e6, help="max environment steps per algo")
    p.add_argument("--eval-every", type=int, default=250_000)
    p.add_argument("--eval-episodes", type=int, default=200)
    p.add_argument("--target", type=float, default=0.95)
    p.add_argument("--dagger-steps", type=int, default=None,
                   help="warm start steps (default: the recipe's 300000; 0: from scratch, which "
                        "also drops the SAC fine-tuning options that need a warm start)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    rows = []
    warm_steps: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as out:
        for algo in args.algos:
            print(f"{algo}:", flush=True)
            recipe = dict(ALGO_ARGS[algo])
            if args.dagger_steps is not None:
                recipe["dagger_steps"] = args.dagger_steps
            if not recipe["dagger_steps"]:
                recipe.pop("actor_warmup_steps", None)
                recipe.pop("bc_weight", None)
            warm_steps[algo] = recipe["dagger_steps"]
            cfg = TrainConfig(algo=algo, scenario=SCENARIO, steps=int(args.budget), out=out,
                              progress_bar=False, tensorboard=False, seed=(args.seed,), **recipe)
            t0 = time.perf_counter()
            # Evaluated in the env (and with the tracker) the policy is trained on.
            env_kwargs = env_kwargs_for(cfg.resolved_scenario(), cfg.observation, cfg.dynamics,
                                        cfg.randomise, cfg.tracker_kind)
            cb = StopAtSuccess(args.eval_every, args.eval_episodes, args.target, env_kwargs, t0)
            res = train_one(cfg, args.seed, extra_callbacks=[cb])
            ep = read_episodes(res.run_dir / "episodes.csv")
            per_episode_s = float(ep["elapsed_s"].mean()) if len(ep["elapsed_s"]) else float("nan")
            best = max((h[2] for h in cb.history), default=float("nan"))
            rows.append((algo, cb.reached, res.total_timesteps, res.wall_time_s, best,
                         per_episode_s, thesis_row("RSP_DG", algo)))

    print()
    print(f"| algo | warm start | steps to {args.target:.0%} | wall s to {args.target:.0%} | "
          "best held-out | our s / training episode | thesis avg elapsed / episode |")
    print("|---|---|---|---|---|---|---|")
    for algo, reached, steps, wall, best, per_ep, th in rows:
        warm = f"DAgger {warm_steps[algo]} steps" if warm_steps[algo] else "none"
        got = (f"{reached[0]} | {reached[1]:.1f}" if reached
               else f"not reached in {steps} | ({wall:.1f} s run)")
        print(f"| {algo} | {warm} | {got} | {best:.3f} | {per_ep:.3f} | "
              f"{th.avg_elapsed if th else '-'} |")


# --------------------------------------------------------------------------- --from-scratch
# Issue 11: every algorithm from scratch (no DAgger, no oracle), the fast trainer beside SB3's.

#: What every algorithm is timed on: the registry's own defaults (hyperparameters, network,
#: ``--n-envs``) on the pendulum-EKF observation (the bundled policy's), PX4-like randomised
#: vehicle; nothing per algorithm, so the rows follow training/algos/hparams.py and the registry.
FROM_SCRATCH_ENV = {"tracker_kind": "pendulum_ekf"}
FROM_SCRATCH_ALGOS = ("vecppo", "ppo", "sac")
#: Held-out success levels whose first wall time is reported.
TARGETS = (0.95, 0.97)


class TrainingClock(StopAtSuccess):
    """``StopAtSuccess`` that also clocks the learning loop alone: wall and CPU seconds from the
    first to the last environment step, evaluations excluded, for env-steps/s."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.loop_wall_s = self.loop_cpu_s = 0.0

    def _mark(self) -> None:
        self._wall0, self._cpu0 = time.perf_counter(), time.process_time()

    def _add(self) -> None:
        self.loop_wall_s += time.perf_counter() - self._wall0
        self.loop_cpu_s += time.process_time() - self._cpu0

    def _evaluate(self) -> bool:
        if hasattr(self, "_wall0"):
            self._add()
        keep_going = super()._evaluate()
        self._mark()
        return keep_going

    def _on_training_start(self) -> None:
        self._keep_going = True  # from scratch: nothing to evaluate before the first step
        self._mark()

    def _on_training_end(self) -> None:
        self._add()


def _from_scratch_row(algo: str, budget: float, args: argparse.Namespace, out: str
                      ) -> dict[str, Any]:
    cfg = TrainConfig(algo=algo, scenario=SCENARIO, steps=int(budget), out=out,
                      n_envs=args.n_envs, progress_bar=False, tensorboard=False,
                      seed=(args.seed,), hparam=tuple(args.hparam), **FROM_SCRATCH_ENV)
    env_kwargs = env_kwargs_for(cfg.resolved_scenario(), cfg.observation, cfg.dynamics,
                                cfg.randomise, cfg.tracker_kind)
    t0 = time.perf_counter()
    cb = TrainingClock(args.eval_every, args.eval_episodes, args.stop_at, env_kwargs, t0)
    res = train_one(cfg, args.seed, extra_callbacks=[cb])
    # The final model on the full held-out set (the last in-training evaluation had fewer).
    model = load_model(algo, str(res.run_dir / "model.zip"))
    ep = run_episodes(lambda obs: model.predict(obs, deterministic=True)[0],
                      Scenario.from_name(SCENARIO), env_kwargs, args.final_episodes,
                      EVAL_SEED_BASE)
    hits = {t: next((h for h in cb.history if h[2] >= t), None) for t in TARGETS}
    return {"algo": algo, "n_envs": cfg.n_envs, "steps": res.total_timesteps,
            "sps": res.total_timesteps / max(cb.loop_wall_s, 1e-9),
            "sps_cpu": res.total_timesteps / max(cb.loop_cpu_s, 1e-9), "hits": hits,
            "final": summarise(ep, 2)["success_rate"], "history": cb.history}


def from_scratch(args: argparse.Namespace) -> None:
    """Env-steps/s, wall time to 95 % and 97 % held-out success and the final held-out success
    of each algorithm, trained from scratch in this one process, one after the other."""
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as out:
        rows = []
        budgets = args.budget * len(args.algos) if len(args.budget) == 1 else args.budget
        if len(budgets) != len(args.algos):
            raise SystemExit("--budget: one value, or one per algorithm")
        for algo, budget in zip(args.algos, budgets, strict=True):
            print(f"{algo} (from scratch):", flush=True)
            rows.append(_from_scratch_row(algo, budget, args, out))
    load1 = os.getloadavg()
    print()
    print(f"3D RSP_DG from scratch, seed {args.seed}, pendulum-EKF observation; held-out "
          f"evaluation every {args.eval_every} steps on {args.eval_episodes} episodes (stops at "
          f"{args.stop_at:.3f}), final on {args.final_episodes}; load average "
          f"{load0[0]:.1f} at the start, {load1[0]:.1f} at the end, {os.cpu_count()} cores")
    print()
    print("| algo | copies | env-steps/s (wall) | env-steps per CPU-s | wall to 95 % | "
          "wall to 97 % | final held-out | steps |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        got = [f"{h[1]:.0f} s ({h[0]} steps)" if h else "not reached" for h in r["hits"].values()]
        print(f"| {r['algo']} | {r['n_envs']} | {r['sps']:.0f} | {r['sps_cpu']:.0f} | "
              f"{got[0]} | {got[1]} | {r['final']:.3f} | {r['steps']} |")


def from_scratch_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description="from-scratch training speed (issue 11)")
    p.add_argument("--from-scratch", action="store_true")
    p.add_argument("--algos", nargs="+", default=list(FROM_SCRATCH_ALGOS), choices=ALGOS,
                   help="registry algorithms, each with its registry defaults")
    p.add_argument("--budget", type=float, nargs="+", default=[3e6],
                   help="max environment steps: one for all, or one per algorithm")
    p.add_argument("--eval-every", type=int, default=250_000)
    p.add_argument("--eval-episodes", type=int, default=200)
    p.add_argument("--final-episodes", type=int, default=1000)
    p.add_argument("--stop-at", type=float, default=0.99,
                   help="stop an algorithm once an evaluation reaches this success")
    p.add_argument("--n-envs", type=int, default=0, help="0: each algorithm's registry default")
    p.add_argument("--hparam", nargs="*", default=[],
                   help="key=JSON overrides for every algorithm (exploring defaults)")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


if __name__ == "__main__":
    import sys

    if "--from-scratch" in sys.argv:
        from_scratch(from_scratch_args())
    else:
        main()
