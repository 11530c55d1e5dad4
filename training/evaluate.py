"""Held-out evaluation of a run directory (SB3 checkpoint) or an exported ONNX policy.

Episode ``k`` of an evaluation is the episode ``GatesEnv.reset(seed=seed_base + k)`` produces:
the episodes are run as copies of one ``GatesVecEnv`` (copy ``k`` seeded ``seed_base + k``, which
the env guarantees is that same episode), each until its first episode ends. Training seeds its
copies ``seed .. seed + n_envs - 1`` (small numbers), so with the default ``seed_base`` of 10**6
no evaluation episode is a training episode's start; a run whose seeds would overlap is refused.

An ONNX file is flown through ``onboard.policy.OnnxPolicy``, the runtime the daemon flies,
one observation at a time; a checkpoint through SB3's deterministic ``predict`` on the batch
(with its VecNormalize statistics when the run has them). The source ``oracle`` is the scripted
oracle (``training.envs.oracle``), which reads the true gate swing from the world: the yardstick
the policies are compared with.

A run trained with ``omega_range_rad_s`` (faster swings than the course's) is evaluated on the
course's own ω range: the option is a training-side choice, like a curriculum; the ω sweep is
where the faster swings are measured.
"""

from __future__ import annotations

import json
import logging
import math
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.contract import Scenario

log = logging.getLogger(__name__)

EVAL_SEED_BASE = 1_000_000
#: The thesis sweeps 0.45-0.90 rad/s; we go on to 2.2, the swing of UZH's pendulum gate.
OMEGA_SWEEP_RAD_S = (0.45, 0.6, 0.75, 0.9, 1.2, 1.5, 1.8, 2.0, 2.2)
#: ``kfrl-eval oracle``: the scripted oracle instead of a trained policy.
ORACLE_SOURCE = "oracle"
#: Env options that only shape training; a held-out evaluation runs without them.
TRAINING_ONLY_OPTIONS = ("omega_range_rad_s",)
#: Copies stepped at once: bounds memory, and keeps a batch-1 ONNX loop's latency per step low.
CHUNK = 500

Actor = Callable[[np.ndarray], np.ndarray]  # (N, obs_dim) -> (N, act_dim) or (N,)


class EvalError(ValueError):
    """Bad evaluation input (missing files, overlapping seeds, ...); names the field."""


@dataclass(frozen=True)
class EvalConfig:
    """kfrl-eval: held-out evaluation of a run directory or an exported ONNX policy."""

    source: str = ""
    """a run directory (config.json + model.zip), an exported policy.onnx, or oracle (the
    scripted oracle, which sees the true gate state)"""
    episodes: int = 1000
    """held-out episodes (seeds seed_base .. seed_base + episodes - 1)"""
    seed_base: int = EVAL_SEED_BASE
    """first held-out seed; must not overlap the run's training seeds"""
    omega_sweep: bool = False
    """also evaluate with every gate's swing fixed at each ω in 0.45..2.2 rad/s"""
    omega_episodes: int = 200
    """episodes per ω of the sweep"""
    omega_grid: tuple[float, ...] = ()
    """the sweep's ω values in rad/s (default 0.45 0.6 0.75 0.9 1.2 1.5 1.8 2.0 2.2)"""
    observation: str = ""
    """override the observation kind (default: the run's, or kf for an ONNX file)"""
    dynamics: str = ""
    """override the vehicle model (default: the run's, or px4)"""
    randomise: bool = True
    """domain-randomise the vehicle (for an ONNX file or the oracle; a run uses its own)"""
    scenario: str = "3d-RSP_DG-continuous"
    """the oracle's scenario (a run or an ONNX file has its own)"""
    course: str = ""
    """evaluate on this course instead of the run's: random (held-out course seeds), thesis,
    slalom, loop or a course file (contract v2); a run on random courses is always evaluated on
    held-out course seeds"""
    onnx: bool = False
    """for a run directory: evaluate RUN_DIR/policy.onnx through OnnxPolicy instead of model.zip"""
    json_out: str = ""
    """write the results as JSON here (default: RUN_DIR/eval.json, or <file>.eval.json)"""
    md_out: str = ""
    """write the results as Markdown here (default: next to the JSON, .md)"""

    def __post_init__(self) -> None:
        if not self.source:
            raise EvalError("source: give a run directory or an .onnx file")
        if not 1 <= self.episodes <= 1_000_000:
            raise EvalError(f"episodes: must be in [1, 1e6], got {self.episodes}")
        if not 1 <= self.omega_episodes <= 100_000:
            raise EvalError(f"omega_episodes: must be in [1, 1e5], got {self.omega_episodes}")
        if self.seed_base < 0:
            raise EvalError(f"seed_base: must be >= 0, got {self.seed_base}")
        if not all(math.isfinite(w) and 0.0 <= w <= 10.0 for w in self.omega_grid):
            raise EvalError(f"omega_grid: every ω must be in [0, 10] rad/s, got {self.omega_grid}")


@dataclass
class Target:
    """What is evaluated: an actor, its scenario and the env options it was trained under."""

    actor: Actor
    scenario: Scenario
    env_kwargs: dict[str, Any]
    kind: str  # "onnx", "sb3" or "oracle"
    path: Path
    run_dir: Path | None
    train_seeds: tuple[int, int] | None  # [first, last] training seed of the vec env's copies


def onnx_actor(path: Path, scenario: Scenario | None = None) -> tuple[Actor, Scenario]:
    from onboard.policy import OnnxPolicy, PolicyError

    try:
        policy = OnnxPolicy(path, expected_scenario=scenario)
    except PolicyError as e:
        raise EvalError(f"source: {e}") from None

    def act(obs: np.ndarray) -> np.ndarray:
        return np.stack([np.asarray(policy.act(o)) for o in obs])

    act.tracker_kind = policy.tracker_kind  # type: ignore[attr-defined]
    return act, policy.scenario


def sb3_actor(run_dir: Path, conf: dict[str, Any]) -> Actor:
    from training.algos.registry import load_model

    zip_path = run_dir / "model.zip"
    if not zip_path.is_file():
        raise EvalError(f"source: {zip_path} not found")
    model = load_model(conf["algo"], str(zip_path))
    norm = None
    vn_path = run_dir / "vecnormalize.pkl"
    if vn_path.is_file():
        with vn_path.open("rb") as f:
            norm = pickle.load(f)  # our own run's statistics (trusted)

    def act(obs: np.ndarray) -> np.ndarray:
        o = norm.normalize_obs(obs) if norm is not None else obs
        a, _ = model.predict(o, deterministic=True)
        return np.asarray(a)

    return act


class OracleActor:
    """The scripted oracle as an actor: ``run_episodes`` binds it to each world it builds (the
    oracle reads the world's truth, not the observation)."""

    def __init__(self) -> None:
        self.world: Any = None

    def bind(self, world: Any) -> None:
        self.world = world

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        from training.envs.oracle import oracle_actions

        return oracle_actions(self.world)


def oracle_target(cfg: EvalConfig) -> Target:
    from onboard.contract import ContractError
    from training import envs

    try:
        sc = Scenario.from_name(cfg.scenario)
    except ContractError as e:
        raise EvalError(f"scenario: {e}") from None
    # The oracle ignores the observation; the pendulum EKF is what a policy would fly on.
    tracker = "pendulum_ekf" if sc.dims == "3d" and sc.gates == "dynamic" else "cv"
    kw = envs.env_kwargs(sc, observation="kf", dynamics="px4", randomise=cfg.randomise,
                         tracker_kind=tracker)
    return Target(OracleActor(), sc, kw, "oracle", Path(ORACLE_SOURCE), None, None)


def load_target(cfg: EvalConfig) -> Target:
    from training import envs

    src = Path(cfg.source)
    if cfg.source == ORACLE_SOURCE and not src.exists():
        target = oracle_target(cfg)
    elif src.is_dir():
        conf_path = src / "config.json"
        if not conf_path.is_file():
            raise EvalError(f"source: {src} has no config.json")
        conf = json.loads(conf_path.read_text())
        sc = Scenario.from_name(conf["scenario"])
        env_kwargs = {k: v for k, v in conf["env_kwargs"].items()
                      if k not in TRAINING_ONLY_OPTIONS}
        seed, n_envs = int(conf["seed"]), int(conf.get("n_envs", 1))
        if cfg.onnx:
            actor, _ = onnx_actor(src / "policy.onnx", sc)
            kind, path = "onnx", src / "policy.onnx"
        else:
            actor, kind, path = sb3_actor(src, conf), "sb3", src / "model.zip"
        target = Target(actor, sc, env_kwargs, kind, path, src, (seed, seed + n_envs - 1))
    elif src.is_file() and src.suffix == ".onnx":
        actor, sc = onnx_actor(src)
        # The env's tracker is the one the model says it was trained with, as onboard.
        env_kwargs = envs.env_kwargs(sc, observation="kf", dynamics="px4",
                                     randomise=cfg.randomise,
                                     tracker_kind=getattr(actor, "tracker_kind", "cv"))
        target = Target(actor, sc, env_kwargs, "onnx", src, None, None)
    else:
        raise EvalError(f"source: {src} is neither a run directory, an .onnx file nor "
                        f"{ORACLE_SOURCE!r}")
    if cfg.observation:
        target.env_kwargs["observation"] = cfg.observation
    if cfg.dynamics:
        target.env_kwargs["dynamics"] = cfg.dynamics
    if cfg.course:
        target.env_kwargs["course"] = cfg.course
    if target.env_kwargs.get("course") == "random":  # never a course training could draw
        target.env_kwargs["course_seeds"] = "heldout"
    return target


def course_gates(env_kwargs: dict[str, Any]) -> int:
    """Gate slots of the env's course(s): a random course has up to ``MAX_GATES``."""
    from training.envs import random_course
    from training.envs.options import resolve_course

    course, _, random_courses = resolve_course(env_kwargs.get("course"),
                                               env_kwargs.get("contract"))
    return random_course.MAX_GATES if random_courses else len(course.gates)


def check_disjoint(train_seeds: tuple[int, int] | None, seed_base: int, episodes: int) -> None:
    if train_seeds is None:
        return
    lo, hi = train_seeds
    if lo <= seed_base + episodes - 1 and seed_base <= hi:
        raise EvalError(f"seed_base: held-out seeds [{seed_base}, {seed_base + episodes - 1}] "
                        f"overlap the run's training seeds [{lo}, {hi}]")


def run_episodes(actor: Actor, scenario: Scenario, env_kwargs: dict[str, Any], episodes: int,
                 seed_base: int, omega_rad_s: float | None = None) -> dict[str, np.ndarray]:
    """Per-episode arrays: score, steps, success, gates_passed, collision (name or ""), the
    miss distance at each gate reached (NaN where not reached) and the distance to the target's
    true centre when the episode ended."""
    from training.envs import GatesVecEnv

    out: dict[str, list[Any]] = {k: [] for k in ("score", "steps", "success", "gates_passed",
                                                 "collision", "miss_m", "final_distance_m")}
    for start in range(0, episodes, CHUNK):
        n = min(CHUNK, episodes - start)
        venv = GatesVecEnv(num_envs=n, dims=scenario.dims, omega_rad_s=omega_rad_s, **env_kwargs)
        venv.seed(seed_base + start)
        if hasattr(actor, "bind"):
            actor.bind(venv)
        obs = venv.reset()
        live = np.ones(n, dtype=bool)
        score = np.zeros(n)
        steps = np.zeros(n, dtype=np.int64)
        final: list[dict[str, Any] | None] = [None] * n
        while live.any():
            actions = actor(obs)
            obs, rewards, dones, infos = venv.step(actions)
            score[live] += rewards[live]
            steps[live] += 1
            for i in np.flatnonzero(dones & live):
                final[i] = infos[i]
                live[i] = False
        venv.close()
        for i in range(n):
            info = final[i] or {}
            out["score"].append(score[i])
            out["steps"].append(steps[i])
            out["success"].append(bool(info.get("success", False)))
            out["gates_passed"].append(int(info.get("gates_passed", 0)))
            out["collision"].append(info.get("collision") or "")
            miss = list(info.get("miss_distance_m", []))
            out["miss_m"].append(miss + [math.nan] * (venv.core.n_gates - len(miss)))
            out["final_distance_m"].append(float(info.get("distance_to_true_centre_m", math.nan)))
    return {k: np.asarray(v) for k, v in out.items()}


def summarise(ep: dict[str, np.ndarray], n_gates: int) -> dict[str, Any]:
    """The thesis' per-run metrics (ch. 5.1.1) over evaluation episodes."""
    n = len(ep["score"])
    success = float(np.mean(ep["success"]))
    avg_rps = float(np.mean(ep["score"] / np.maximum(ep["steps"], 1)))
    collisions = {str(k): int(v) for k, v in zip(*np.unique(ep["collision"], return_counts=True),
                                                  strict=True) if k}
    return {
        "episodes": n,
        "success_rate": success,
        "avg_reward_per_step": avg_rps,
        "success_x_avg_reward": success * avg_rps,
        "mean_episode_steps": float(np.mean(ep["steps"])),
        "mean_score": float(np.mean(ep["score"])),
        "gate_pass_rates": [float(np.mean(ep["gates_passed"] >= g + 1)) for g in range(n_gates)],
        "collisions": collisions,
        # How close the reached gates were passed, and how far off the centre the failed
        # episodes ended: the failure mode behind a success rate.
        "miss_m_median": _nan_stat(np.nanmedian, ep["miss_m"]),
        "miss_m_p95": _nan_stat(lambda a: np.nanpercentile(a, 95), ep["miss_m"]),
        "failed_final_distance_m_median": _nan_stat(
            np.nanmedian, ep["final_distance_m"][~ep["success"].astype(bool)]),
        # 95 % Wilson interval: 1000 episodes at 99 % success are 97.8-99.5 %, say so.
        "success_ci95": list(wilson_interval(int(np.sum(ep["success"])), n)),
    }


def _nan_stat(fn: Callable[[np.ndarray], Any], a: np.ndarray) -> float | None:
    """``fn`` over the finite entries of ``a``, None (JSON null) when there are none."""
    a = np.asarray(a, dtype=np.float64)
    return float(fn(a)) if np.isfinite(a).any() else None


def wilson_interval(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


def to_markdown(res: dict[str, Any]) -> str:
    m = res["metrics"]
    lines = [
        f"## Evaluation of `{res['source']}` ({res['kind']}, {res['scenario']})",
        "",
        f"{m['episodes']} held-out episodes, seeds {res['seed_base']}..."
        f"{res['seed_base'] + m['episodes'] - 1}; env {json.dumps(res['env_kwargs'])}",
        "",
        "| metric | value |",
        "|---|---|",
        f"| success rate | {m['success_rate']:.3f} (95 % CI {m['success_ci95'][0]:.3f}-"
        f"{m['success_ci95'][1]:.3f}) |",
        f"| avg reward per step | {m['avg_reward_per_step']:.4f} |",
        f"| success x avg reward | {m['success_x_avg_reward']:.4f} |",
        f"| mean episode length (steps) | {m['mean_episode_steps']:.1f} |",
        f"| miss distance p50 / p95 (m) | {_metres(m['miss_m_median'])} / "
        f"{_metres(m['miss_m_p95'])} |",
    ]
    lines += [f"| gate {g + 1} pass rate | {r:.3f} |" for g, r in enumerate(m["gate_pass_rates"])]
    lines += [f"| collisions: {k} | {v} |" for k, v in sorted(m["collisions"].items())]
    if res.get("omega_sweep"):
        lines += ["", "### Gate speed sweep", "",
                  "| ω (rad/s) | success | mean steps | miss p50 / p95 (m) | failures |",
                  "|---|---|---|---|---|"]
        lines += [f"| {row['omega_rad_s']:.2f} | {row['success_rate']:.3f} | "
                  f"{row['mean_episode_steps']:.1f} | {_metres(row['miss_m_median'])} / "
                  f"{_metres(row['miss_m_p95'])} | {_failures(row)} |"
                  for row in res["omega_sweep"]]
    return "\n".join(lines) + "\n"


def _metres(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def _failures(row: dict[str, Any]) -> str:
    """Collision kinds and time-outs of a sweep row, e.g. ``fov 3, passed_off_centre 2``."""
    kinds = dict(row["collisions"])
    timeouts = row["episodes"] - round(row["success_rate"] * row["episodes"]) - sum(kinds.values())
    if timeouts:
        kinds["time limit"] = timeouts
    return ", ".join(f"{k} {v}" for k, v in sorted(kinds.items())) or "-"


def evaluate(target: Target, episodes: int, seed_base: int, omega_sweep: bool = False,
             omega_episodes: int = 200,
             omega_grid: tuple[float, ...] = OMEGA_SWEEP_RAD_S) -> dict[str, Any]:
    check_disjoint(target.train_seeds, seed_base, episodes)
    n_gates = course_gates(target.env_kwargs)
    ep = run_episodes(target.actor, target.scenario, target.env_kwargs, episodes, seed_base)
    res: dict[str, Any] = {
        "source": str(target.path), "kind": target.kind, "scenario": target.scenario.name,
        "env_kwargs": target.env_kwargs, "seed_base": seed_base, "metrics": summarise(ep, n_gates),
    }
    if omega_sweep:
        if target.scenario.gates != "dynamic":
            raise EvalError("omega_sweep: the scenario has static gates")
        rows = []
        for omega in omega_grid:
            e = run_episodes(target.actor, target.scenario, target.env_kwargs, omega_episodes,
                             seed_base, omega_rad_s=omega)
            rows.append({"omega_rad_s": omega, **summarise(e, n_gates)})
        res["omega_sweep"] = rows
    return res


def run_eval(cfg: EvalConfig) -> dict[str, Any]:
    """Evaluate, write JSON + Markdown, return the results (with the Markdown under "markdown")."""
    target = load_target(cfg)
    res = evaluate(target, cfg.episodes, cfg.seed_base, cfg.omega_sweep, cfg.omega_episodes,
                   cfg.omega_grid or OMEGA_SWEEP_RAD_S)
    md = to_markdown(res)
    if cfg.json_out:
        json_path = Path(cfg.json_out)
    elif target.run_dir is not None:
        json_path = target.run_dir / ("eval_onnx.json" if target.kind == "onnx" else "eval.json")
    else:
        json_path = target.path.with_name(target.path.name + ".eval.json")
    md_path = Path(cfg.md_out) if cfg.md_out else json_path.with_suffix(".md")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(res, indent=2) + "\n")
    md_path.write_text(md)
    res["markdown"] = md
    res["files"] = [str(json_path), str(md_path)]
    return res
