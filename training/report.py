"""``kfrl-report``: the thesis' Tables 5.1/5.2 regenerated from run directories, beside the
thesis' numbers, plus learning curves, trajectory plots and the gate-speed sweep.

Tables: per (scenario, algorithm), over the first ``episodes`` (1000, as the thesis) training
episodes of each seed's ``episodes.csv``, averaged over seeds (± std where there are several).
Fixed-start scenarios go to Table 5.1, random-start ones to 5.2. The thesis reports 3D runs only;
other rows show "-" in its columns. "Avg elapsed" is our per-episode wall-clock time in seconds.

``--beside CSV`` puts another campaign's training success and held-out success beside each row
(matched on scenario and algorithm; "-" where it has no such row): the from-scratch tables carry
the warm-start campaign's this way. The CSV is a ``tables.csv`` that kfrl-report wrote, or any
CSV with its ``scenario``, ``algo``, ``success_rate``, ``heldout_success`` columns (``_std``
columns and ``heldout_episodes`` optional).
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard.contract import Scenario
from training.thesis_results import thesis_row

log = logging.getLogger(__name__)

METRICS = ("total_episodes", "goal_reached", "avg_elapsed_s", "avg_reward_per_step",
           "success_rate", "success_x_avg_reward")


class ReportError(ValueError):
    """No usable run directory, or a broken one; names it."""


@dataclass(frozen=True)
class ReportConfig:
    """kfrl-report: Tables 5.1/5.2, learning curves, trajectories and the speed sweep."""

    run_dirs: tuple[str, ...] = ()
    """run directories, or parents of run directories"""
    out: str = "runs/report"
    """output directory for the Markdown, CSV and PNG files"""
    episodes: int = 1000
    """first N training episodes per run that the tables use (the thesis: 1000)"""
    window: int = 50
    """moving-average window (episodes) of the learning curves"""
    trajectories: int = 3
    """evaluation episodes drawn per run in the trajectory plots (0: none)"""
    trajectory_runs: int = 4
    """at most this many runs get trajectory plots"""
    beside: str = ""
    """a tables.csv of another campaign whose training and held-out success sit beside each row
    (e.g. the warm-start campaign's beside the from-scratch one; empty: none)"""
    beside_label: str = "warm start"
    """the header of the --beside columns"""

    def __post_init__(self) -> None:
        if not self.run_dirs:
            raise ReportError("run_dirs: give at least one run directory")
        if self.episodes < 1 or self.window < 1:
            raise ReportError(f"episodes/window: must be >= 1, got {self.episodes}/{self.window}")
        if self.trajectories < 0 or self.trajectory_runs < 0:
            raise ReportError("trajectories/trajectory_runs: must be >= 0")


@dataclass
class Run:
    path: Path
    config: dict[str, Any]
    episodes: dict[str, np.ndarray]

    @property
    def scenario(self) -> Scenario:
        return Scenario.from_name(self.config["scenario"])

    @property
    def key(self) -> tuple[str, str]:
        return (self.config["scenario"], self.config["algo"])


def find_runs(paths: tuple[str, ...]) -> list[Run]:
    dirs: list[Path] = []
    for p in map(Path, paths):
        if (p / "config.json").is_file():
            dirs.append(p)
        elif p.is_dir():
            dirs += sorted(d for d in p.iterdir() if (d / "config.json").is_file())
        else:
            raise ReportError(f"run_dirs: {p} is not a directory")
    runs = []
    for d in dirs:
        csv_path = d / "episodes.csv"
        if not csv_path.is_file():
            log.warning("%s: no episodes.csv, skipped", d)
            continue
        runs.append(Run(d, json.loads((d / "config.json").read_text()), read_episodes(csv_path)))
    if not runs:
        raise ReportError(f"run_dirs: no run directory with config.json and episodes.csv in {paths}")
    return runs


def read_episodes(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, np.ndarray] = {}
    for name in ("score", "goal_reached", "steps", "elapsed_s", "avg_reward_per_step"):
        cols[name] = np.array([float(r[name]) for r in rows], dtype=np.float64)
    return cols


def run_metrics(ep: dict[str, np.ndarray], first: int) -> dict[str, float]:
    """The thesis' per-run columns over the first ``first`` episodes."""
    n = min(first, len(ep["score"]))
    if n == 0:
        return {m: float("nan") for m in METRICS} | {"total_episodes": 0.0}
    goal = float(np.sum(ep["goal_reached"][:n]))
    rps = float(np.mean(ep["avg_reward_per_step"][:n]))
    return {
        "total_episodes": float(n),
        "goal_reached": goal,
        "avg_elapsed_s": float(np.mean(ep["elapsed_s"][:n])),
        "avg_reward_per_step": rps,
        "success_rate": goal / n,
        "success_x_avg_reward": goal / n * rps,
    }


#: Per-run columns beside the thesis': held-out success (``kfrl-eval``'s RUN_DIR/eval.json),
#: the warm start's and the RL phase's wall time and the RL phase's environment steps
#: (config.json "result", written by kfrl-train).
EXTRAS = ("heldout_success", "heldout_episodes", "warm_start_s", "rl_wall_s", "rl_env_steps")


def run_extras(run: Run) -> dict[str, float]:
    """A run's held-out success (nan without eval.json) and wall times (nan if unfinished)."""
    result = run.config.get("result", {})
    out = {"heldout_success": math.nan, "heldout_episodes": math.nan,
           "warm_start_s": float(result.get("dagger_wall_time_s", math.nan)),
           "rl_wall_s": float(result.get("wall_time_s", math.nan)),
           "rl_env_steps": float(result.get("total_timesteps", math.nan))}
    p = run.path / "eval.json"
    if p.is_file():
        try:
            metrics = json.loads(p.read_text()).get("metrics")
            if metrics is not None:  # an omega-sweep-only result has none
                out["heldout_success"] = float(metrics["success_rate"])
                out["heldout_episodes"] = float(metrics["episodes"])
        except (AttributeError, KeyError, TypeError, ValueError) as e:
            raise ReportError(f"{p}: not a kfrl-eval result ({e})") from e
    return out


def table_rows(runs: list[Run], first: int) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        groups[r.key].append(r)
    rows = []
    for (scenario, algo), members in sorted(groups.items()):
        sc = Scenario.from_name(scenario)
        per_seed = [run_metrics(m.episodes, first) for m in members]
        row: dict[str, Any] = {
            "table": "5.1" if sc.start == "fixed" else "5.2", "scenario": scenario,
            "run": f"{sc.thesis_name}_{algo.upper()}", "algo": algo, "seeds": len(members),
        }
        for m in METRICS:
            vals = np.array([p[m] for p in per_seed])
            row[m] = float(np.mean(vals))
            row[f"{m}_std"] = float(np.std(vals)) if len(vals) > 1 else 0.0
        extras = [run_extras(m) for m in members]
        for m in EXTRAS:
            vals = np.array([e[m] for e in extras], dtype=np.float64)
            row[m] = float(np.mean(vals)) if np.all(np.isfinite(vals)) else float("nan")
            row[f"{m}_std"] = float(np.std(vals)) if len(vals) > 1 and np.isfinite(row[m]) else 0.0
        th = thesis_row(sc.thesis_name, algo) if sc.dims == "3d" else None
        for m in ("total_episodes", "goal_reached", "avg_elapsed", "avg_reward_per_step",
                  "success_rate", "success_x_avg_reward"):
            row[f"thesis_{m}"] = getattr(th, m) if th is not None else None
        rows.append(row)
    return rows


def _fmt(v: Any, std: float = 0.0, digits: int = 3, fixed: bool = False) -> str:
    """Counts print as integers when they are whole; ``fixed`` (rates) always with ``digits``."""
    if v is None:
        return "-"
    if isinstance(v, float) and not np.isfinite(v):
        return "nan"
    whole = isinstance(v, float) and float(v).is_integer() and not fixed
    s = f"{v:g}" if whole or not isinstance(v, float) else f"{v:.{digits}f}"
    return f"{s} ± {std:.{digits}f}" if std else s


_HEADER = ("run | scenario | seeds | episodes | goal reached | avg elapsed (s) | avg reward/step | "
           "success | success x reward | held-out success (episodes) | warm start s | RL wall s | "
           "RL env steps")
_THESIS_HEADER = ("thesis: goal | thesis: elapsed | thesis: reward/step | thesis: success | "
                  "thesis: success x reward")


def _cells(r: dict[str, Any]) -> list[str]:
    """A row's own columns, then (with --beside) the other campaign's, then the thesis'."""
    cells = [
        r["run"], r["scenario"], str(r["seeds"]),
        _fmt(r["total_episodes"], r["total_episodes_std"], 1),
        _fmt(r["goal_reached"], r["goal_reached_std"], 1),
        _fmt(r["avg_elapsed_s"], r["avg_elapsed_s_std"], fixed=True),
        _fmt(r["avg_reward_per_step"], r["avg_reward_per_step_std"], fixed=True),
        _fmt(r["success_rate"], r["success_rate_std"], fixed=True),
        _fmt(r["success_x_avg_reward"], r["success_x_avg_reward_std"], fixed=True),
        _fmt(r["heldout_success"], r["heldout_success_std"], fixed=True)
        + (f" ({r['heldout_episodes']:g})" if np.isfinite(r["heldout_episodes"]) else ""),
        _fmt(r["warm_start_s"], r["warm_start_s_std"], 0),
        _fmt(r["rl_wall_s"], r["rl_wall_s_std"], 0),
        _fmt(r["rl_env_steps"], r["rl_env_steps_std"], 0),
    ]
    if "beside_success_rate" in r:
        for m in BESIDE:
            cells.append(_fmt(r[f"beside_{m}"], r[f"beside_{m}_std"] or 0.0, fixed=True))
    return [
        *cells, _fmt(r["thesis_goal_reached"]), _fmt(r["thesis_avg_elapsed"], fixed=True),
        _fmt(r["thesis_avg_reward_per_step"], fixed=True),
        _fmt(r["thesis_success_rate"], fixed=True),
        _fmt(r["thesis_success_x_avg_reward"], fixed=True),
    ]


def tables_markdown(rows: list[dict[str, Any]], first: int, beside_label: str = "") -> str:
    """Tables 5.1 and 5.2; ``beside_label`` heads the --beside columns where rows carry them."""
    beside = any("beside_success_rate" in r for r in rows)
    header = _HEADER + (f" | {beside_label}: success | {beside_label}: held-out" if beside
                        else "") + " | " + _THESIS_HEADER
    n_cols = header.count("|") + 1
    out = []
    for table, title in (("5.1", "fixed starting point (FSP)"), ("5.2", "random starting point (RSP)")):
        sel = sorted((r for r in rows if r["table"] == table),
                     key=lambda r: (not r["scenario"].startswith("3d"), r["scenario"], r["algo"]))
        if not sel:
            continue
        out += [f"### Table {table}: {title}, first {first} training episodes", "",
                f"| {header} |", "|" + "---|" * n_cols]
        out += ["| " + " | ".join(_cells(r)) + " |" for r in sel]
        out.append("")
    return "\n".join(out)


#: the --beside columns, each with its ``_std``
BESIDE = ("success_rate", "heldout_success")


def read_beside(path: Path) -> dict[tuple[str, str], dict[str, float]]:
    """(scenario, algo) -> the --beside CSV's success columns (nan where a cell is empty)."""
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise ReportError(f"beside: cannot read {path}: {e}") from e
    need = {"scenario", "algo", *BESIDE}
    if not rows or not need <= set(rows[0]):
        raise ReportError(f"beside: {path} needs the columns {sorted(need)}")
    out = {}
    for r in rows:
        try:
            out[(r["scenario"], r["algo"])] = {
                k: float(r.get(k) or "nan") for k in (*BESIDE, *(f"{m}_std" for m in BESIDE))}
        except ValueError as e:
            raise ReportError(f"beside: {path}: {e}") from e
    return out


def add_beside(rows: list[dict[str, Any]], beside: dict[tuple[str, str], dict[str, float]]) -> None:
    """Every row gets ``beside_<m>`` and ``beside_<m>_std`` (None without a matching row)."""
    for r in rows:
        b = beside.get((r["scenario"], r["algo"]))
        for m in BESIDE:
            r[f"beside_{m}"] = b[m] if b else None
            std = b[f"{m}_std"] if b else 0.0
            r[f"beside_{m}_std"] = std if np.isfinite(std) else 0.0


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` episodes (shorter at the start)."""
    c = np.cumsum(np.insert(x, 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_learning_curves(runs: list[Run], path: Path, window: int, first: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for r in runs:
        groups[r.key].append(r)
    scenarios = sorted({k[0] for k in groups})
    fig, axes = plt.subplots(len(scenarios), 2, figsize=(11, 3.2 * len(scenarios)), squeeze=False)
    for row, sc in enumerate(scenarios):
        for (scn, algo), members in sorted(groups.items()):
            if scn != sc:
                continue
            for col, metric in enumerate(("goal_reached", "avg_reward_per_step")):
                curves = [moving_average(m.episodes[metric][:first], window) for m in members]
                n = min(len(c) for c in curves)
                if n == 0:
                    continue
                stack = np.stack([c[:n] for c in curves])
                mean, std = stack.mean(axis=0), stack.std(axis=0)
                x = np.arange(1, n + 1)
                ax = axes[row, col]
                ax.plot(x, mean, label=f"{algo} ({len(members)} seeds)")
                ax.fill_between(x, mean - std, mean + std, alpha=0.25)
        axes[row, 0].set_ylabel(f"{sc}\nsuccess (avg {window})")
        axes[row, 1].set_ylabel(f"reward/step (avg {window})")
        for ax in axes[row]:
            ax.set_xlabel("training episode")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_trajectories(run: Run, path: Path, n_episodes: int) -> bool:
    """A row of the env's rgb_array renders after ``n_episodes`` held-out episodes."""
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from training.evaluate import EVAL_SEED_BASE, EvalConfig, load_target

    try:
        target = load_target(EvalConfig(source=str(run.path)))
    except Exception as e:  # a run being written, or an algorithm this build cannot load
        log.warning("%s: no trajectory plot: %s", run.path, e)
        return False
    import training.envs  # noqa: F401 (registers the ids)

    sc = target.scenario
    env = gym.make(f"kfrl/Gates{sc.dims.upper()}-v0", render_mode="rgb_array", **target.env_kwargs)
    fig, axes = plt.subplots(1, n_episodes, figsize=(5 * n_episodes, 4), squeeze=False)
    for k in range(n_episodes):
        obs, _ = env.reset(seed=EVAL_SEED_BASE + k)
        done, info = False, {}
        while not done:
            a = target.actor(np.asarray(obs)[None])[0]
            obs, _r, term, trunc, info = env.step(a)
            done = term or trunc
        ax = axes[0, k]
        ax.imshow(env.render())
        ax.set_title(f"seed {EVAL_SEED_BASE + k}: "
                     f"{'success' if info.get('success') else info.get('collision') or 'timeout'}",
                     fontsize=9)
        ax.axis("off")
    env.close()
    fig.suptitle(f"{run.config['run_id']} ({target.kind})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def plot_speed_sweep(runs: list[Run], path: Path) -> bool:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    drawn = False
    for r in runs:
        for name in ("eval_onnx.json", "eval.json"):
            p = r.path / name
            if not p.is_file():
                continue
            res = json.loads(p.read_text())
            sweep = res.get("omega_sweep")
            if not sweep:
                continue
            ax.plot([s["omega_rad_s"] for s in sweep], [s["success_rate"] for s in sweep], "o-",
                    label=f"{r.config['run_id']} ({res.get('kind', '?')})")
            drawn = True
    if drawn:
        ax.axvspan(0.45, 0.90, color="grey", alpha=0.15, label="thesis range / training range")
        ax.set_xlabel("gate swing ω (rad/s)")
        ax.set_ylabel("held-out success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(path, dpi=90)
    plt.close(fig)
    return drawn


def make_report(cfg: ReportConfig) -> dict[str, Any]:
    runs = find_runs(cfg.run_dirs)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = table_rows(runs, cfg.episodes)
    if cfg.beside:
        add_beside(rows, read_beside(Path(cfg.beside)))
    md = tables_markdown(rows, cfg.episodes, cfg.beside_label)
    files = [out / "tables.md", out / "tables.csv", out / "learning_curves.png"]
    (out / "tables.md").write_text(md)
    write_csv(rows, out / "tables.csv")
    plot_learning_curves(runs, out / "learning_curves.png", cfg.window, cfg.episodes)
    if cfg.trajectories:
        for r in runs[: cfg.trajectory_runs]:
            p = out / f"trajectories_{r.config['run_id']}.png"
            if plot_trajectories(r, p, cfg.trajectories):
                files.append(p)
    if plot_speed_sweep(runs, out / "speed_sweep.png"):
        files.append(out / "speed_sweep.png")
    return {"markdown": md, "rows": rows, "files": [str(f) for f in files]}
