"""``kfrl-sweep``: algorithms x scenarios x seeds, as local processes or as Ray tasks.

Every job is one ``python -m training.cli train ...`` process writing the same run directory
layout as ``kfrl-train`` (``<out>/<scenario>_<algo>_<observation>_s<seed>``), its output going
to ``<run_dir>/train.log``. A run directory holding the ``done`` marker (written last by a
finished training) is skipped, so an interrupted sweep resumes where it stopped. Algorithm and
scenario pairs that cannot go together (DQN family on continuous actions, SAC/TD3/DDPG on
discrete) are left out and listed.

``--ray-address auto|HOST:PORT`` runs the identical commands as Ray tasks (one CPU each); the
output directory must then be visible to every node (a shared file system). Ray is an optional
extra (``pip install -e '.[ray]'``), imported only when asked for.
"""

from __future__ import annotations

import logging
import shlex
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard.contract import THESIS_SCENARIOS, ContractError, Scenario
from training.algos.registry import ALGOS, spec
from training.train import default_run_id, is_done

log = logging.getLogger(__name__)


class SweepError(ValueError):
    """A bad sweep configuration, or Ray asked for but not installed."""


@dataclass(frozen=True)
class SweepConfig:
    """kfrl-sweep: train every algorithm on every scenario for every seed."""

    algos: tuple[str, ...] = ("ddpg", "sac", "ppo")
    """algorithms (ddpg, td3, sac, ppo, dqn, d3qn, per)"""
    scenarios: tuple[str, ...] = tuple(s.name for s in THESIS_SCENARIOS if s.dims == "3d")
    """scenario names (default: the thesis' four 3D scenarios)"""
    seeds: tuple[int, ...] = (0, 1, 2)
    """seeds per (algorithm, scenario)"""
    steps: int = 0
    """per-run budget in environment steps (0: use --episodes)"""
    episodes: int = 1000
    """per-run budget in training episodes (the thesis: 1000)"""
    n_envs: int = 0
    """vectorised environment copies per run (0: each algorithm's default)"""
    observation: str = "kf"
    """kf, truth or raw"""
    out: str = "runs"
    """parent directory of the run directories"""
    workers: int = 2
    """local parallel processes (ignored with --ray-address)"""
    ray_address: str = ""
    """run on Ray: 'auto' or HOST:PORT of a running cluster (empty: local processes)"""
    train_args: str = ""
    """extra kfrl-train arguments for every job as one string, e.g. --train-args='--net-arch 64 64'"""
    eval_episodes: int = 0
    """after training, evaluate each run on this many held-out episodes with kfrl-eval
    (RUN_DIR/eval.json, what kfrl-report's held-out column reads; 0: no evaluation)"""

    def __post_init__(self) -> None:
        bad = [a for a in self.algos if a not in ALGOS]
        if bad or not self.algos:
            raise SweepError(f"algos: must be a non-empty subset of {ALGOS}, got {self.algos}")
        for s in self.scenarios:
            try:
                Scenario.from_name(s)
            except ContractError as e:
                raise SweepError(f"scenarios: {e}") from None
        if not self.seeds:
            raise SweepError("seeds: give at least one seed")
        if not 1 <= self.workers <= 64:
            raise SweepError(f"workers: must be in [1, 64], got {self.workers}")
        try:
            shlex.split(self.train_args)
        except ValueError as e:
            raise SweepError(f"train_args: {e}") from None
        if not 0 <= self.eval_episodes <= 1_000_000:
            raise SweepError(f"eval_episodes: must be in [0, 1000000], got {self.eval_episodes}")
        if self.steps < 0 or self.episodes < 0 or (self.steps == 0 and self.episodes == 0):
            raise SweepError(f"steps/episodes: give a positive budget, got {self.steps}/{self.episodes}")


@dataclass(frozen=True)
class Job:
    run_id: str
    run_dir: Path
    argv: tuple[str, ...]  # kfrl-train arguments
    eval_argv: tuple[str, ...] = ()  # kfrl-eval arguments (empty: no evaluation)


def compatible(algo: str, sc: Scenario) -> bool:
    return spec(algo).trains_on(sc.actions)


def plan(cfg: SweepConfig) -> tuple[list[Job], list[str]]:
    """(jobs, incompatible algo/scenario pairs)."""
    jobs, incompatible = [], []
    for name in cfg.scenarios:
        sc = Scenario.from_name(name)
        for algo in cfg.algos:
            if not compatible(algo, sc):
                incompatible.append(f"{algo} x {name}")
                continue
            for seed in cfg.seeds:
                run_id = default_run_id(name, algo, cfg.observation, seed)
                argv = ("--algo", algo, "--scenario", name, "--seed", str(seed),
                        "--steps", str(cfg.steps), "--episodes", str(cfg.episodes),
                        "--n-envs", str(cfg.n_envs), "--observation", cfg.observation,
                        "--out", cfg.out, "--no-progress-bar", *shlex.split(cfg.train_args))
                run_dir = Path(cfg.out) / run_id
                eval_argv = ((str(run_dir), "--episodes", str(cfg.eval_episodes))
                             if cfg.eval_episodes else ())
                jobs.append(Job(run_id, run_dir, argv, eval_argv))
    return jobs, incompatible


def run_job(argv: tuple[str, ...], run_dir: str,
            eval_argv: tuple[str, ...] = ()) -> tuple[str, int, float]:
    """One training process, then (if ``eval_argv``) one kfrl-eval process; returns (run_dir,
    exit code of the first that failed or 0, wall seconds). A finished run (``done``) is not
    trained again, and one with an ``eval.json`` is not evaluated again. Also the Ray task body."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rc = 0
    if not is_done(d):
        with (d / "train.log").open("w") as logf:
            rc = subprocess.call([sys.executable, "-m", "training.cli", "train", *argv],
                                 stdout=logf, stderr=subprocess.STDOUT)
    if rc == 0 and eval_argv and not (d / "eval.json").is_file():
        with (d / "eval.log").open("w") as logf:
            rc = subprocess.call([sys.executable, "-m", "training.cli", "eval", *eval_argv],
                                 stdout=logf, stderr=subprocess.STDOUT)
    return run_dir, rc, time.perf_counter() - t0


def _run_local(jobs: list[Job], workers: int) -> list[tuple[str, int, float]]:
    # Threads only wait on child processes: the work (and torch) lives in the children.
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda j: run_job(j.argv, str(j.run_dir), j.eval_argv), jobs))


def _run_ray(jobs: list[Job], address: str) -> list[tuple[str, int, float]]:
    try:
        import ray
    except ImportError:
        raise SweepError("ray_address: Ray is not installed; install the optional extra with "
                         "pip install -e '.[ray]', or run without --ray-address") from None
    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(run_job)
    return list(ray.get([remote.remote(j.argv, str(j.run_dir), j.eval_argv) for j in jobs]))


def run_sweep(cfg: SweepConfig) -> dict[str, Any]:
    jobs, incompatible = plan(cfg)
    def finished(j: Job) -> bool:
        return is_done(j.run_dir) and (not j.eval_argv or (j.run_dir / "eval.json").is_file())

    todo = [j for j in jobs if not finished(j)]
    skipped = [j.run_id for j in jobs if finished(j)]
    log.info("sweep: %d jobs, %d already done, %d to run on %s", len(jobs), len(skipped),
             len(todo), f"ray {cfg.ray_address}" if cfg.ray_address else f"{cfg.workers} workers")
    results = _run_ray(todo, cfg.ray_address) if cfg.ray_address else _run_local(todo, cfg.workers)
    failed = [Path(d).name for d, rc, _ in results if rc != 0 or not is_done(Path(d))]
    for d, rc, _ in results:
        if rc != 0:
            log.error("job %s failed (exit %d): see %s and eval.log there", Path(d).name, rc,
                      Path(d) / "train.log")
    return {
        "jobs": len(jobs),
        "ran": [Path(d).name for d, rc, _ in results if rc == 0],
        "skipped_done": skipped,
        "failed": failed,
        "incompatible": incompatible,
        "wall_s": {Path(d).name: round(t, 1) for d, _, t in results},
    }
