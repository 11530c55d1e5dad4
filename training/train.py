"""Training runs: one (algorithm, scenario, seed) -> one run directory.

    runs/<run_id>/config.json        resolved config: algo, scenario, run_id, seed, hparams, env
    runs/<run_id>/model.zip          the final SB3 checkpoint (what ``kfrl-export`` reads)
    runs/<run_id>/vecnormalize.pkl   only with ``normalize=True``
    runs/<run_id>/episodes.csv       one row per finished training episode (thesis ch. 5.1.1)
    runs/<run_id>/checkpoints/       periodic checkpoints (``checkpoint_every``)
    runs/<run_id>/tb/                TensorBoard logs
    runs/<run_id>/done               written last: the sweep skips runs that have it

Algorithms, their classes and hyperparameters come from the registry
(``training.algos.registry``: the thesis' listings); ``--net-arch`` and ``--hparam`` overrides win
over them. Torch runs on one thread by default (``--torch-threads``; docs/training.md has why).

A run is four steps, each its own function: :func:`build_run` (config.json, env, model),
:func:`warm_start` (DAgger, optional), :func:`fit` (``learn``) and :func:`write_run` (model,
statistics, the final config.json and the ``done`` marker).
"""

from __future__ import annotations

import json
import logging
import math
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard import contract
from onboard.contract import ContractError, Scenario
from training.algos.fitting import fit_to_budget, json_safe, materialise
from training.algos.recipe import ScoreLogger, shaped
from training.algos.registry import ALGOS, CONTINUOUS_ALGOS, DISCRETE_ALGOS, spec
from training.envs import ENV_IDS, GatesVecEnv, env_kwargs
from training.episodes import EpisodeLogger
from training.provenance import git_state

log = logging.getLogger(__name__)

OBSERVATIONS = ("kf", "truth", "raw")
DYNAMICS = ("kinematic", "px4")
DONE_MARKER = "done"


class TrainError(ValueError):
    """A training configuration is invalid; the message names the field."""


@dataclass(frozen=True)
class TrainConfig:
    """kfrl-train: train one algorithm on one scenario for one or more seeds."""

    algo: str = "sac"
    """algorithm: ddpg, td3, sac, ppo (both action kinds), dqn, d3qn, per (2D discrete only)"""
    scenario: str = ""
    """scenario name, e.g. 3d-RSP_DG-continuous; overrides --dims/--gates/--start/--actions"""
    dims: str = "3d"
    """2d or 3d (ignored with --scenario)"""
    gates: str = "dynamic"
    """static or dynamic gates (ignored with --scenario)"""
    start: str = "random"
    """fixed or random starting point (ignored with --scenario)"""
    actions: str = ""
    """discrete or continuous; default: discrete in 2D for the DQN family, else continuous"""
    seed: tuple[int, ...] = (0,)
    """training seed(s); one run directory per seed"""
    steps: int = 0
    """budget in environment steps (summed over the vectorised copies)"""
    episodes: int = 0
    """budget in finished training episodes (used when --steps is 0; default 1000 then)"""
    n_envs: int = 0
    """vectorised environment copies (0: the hparams set's: in 3D PPO 128, SAC/TD3/DDPG 8,
    vecppo 512; protocol PPO 16; thesis 1)"""
    hparams: str = "default"
    """hyperparameter set: default (the from-scratch recipe for ppo/sac/td3/ddpg in 3D, the
    registry's own otherwise), protocol (from scratch for the thesis' 1000-episode protocol) or
    thesis (the thesis' listings, 1 copy, 1000 episodes)"""
    observation: str = "kf"
    """what the policy sees: kf (Kalman prediction), truth (true gate state) or raw (detections)"""
    dynamics: str = "px4"
    """vehicle model: px4 (PX4-like velocity response) or kinematic (the thesis)"""
    randomise: bool = True
    """domain-randomise the vehicle response per episode (px4 dynamics only)"""
    tracker_kind: str = ""
    """kf observation's tracker: cv or pendulum_ekf (3D dynamic gates only); empty: the hparams
    set's (pendulum_ekf for the 3D recipe on dynamic gates, else cv)"""
    omega_range_rad_s: tuple[float, ...] = ()
    """train on gate swings drawn from this ω range LO HI (rad/s) instead of the course's
    (e.g. 0.45 2.2); held-out evaluation stays on the course's range"""
    course: str = ""
    """the course: empty for the thesis' (contract v1); random (a new random course per episode),
    a bundled name (thesis, slalom, loop) or a course file: contract v2 (docs/training.md, "Any
    course")"""
    net_arch: tuple[int, ...] = ()
    """hidden layer sizes of actor and critic, e.g. 64 64 (default: from the hparams)"""
    hparam: tuple[str, ...] = ()
    """SB3 keyword overrides as key=JSON, e.g. learning_rate=1e-3 n_steps=256"""
    normalize: bool = False
    """wrap the training env in VecNormalize (observations only; exported into the ONNX)"""
    checkpoint_every: int = 0
    """save a checkpoint every this many environment steps (0: only the final model)"""
    tensorboard: bool = True
    """write TensorBoard logs to RUN_DIR/tb"""
    progress_bar: bool = True
    """show SB3's progress bar (tqdm/rich)"""
    out: str = "runs"
    """parent directory of the run directories"""
    run_id: str = ""
    """run directory name (default: <scenario>_<algo>_<observation>_s<seed>); gets _s<seed> with
    several seeds"""
    dagger_steps: int = 0
    """warm start: environment steps of DAgger imitation of the scripted oracle before RL
    (training/pretrain.py; 0: none)"""
    init_from: str = ""
    """start from this run's policy weights (a run directory or its model.zip; same algorithm,
    network and observation), keeping this run's own exploration noise (training/finetune.py)"""
    dagger_rounds: int = 20
    """DAgger rounds (the oracle's share decays from 1 to 0 over them)"""
    actor_warmup_steps: int = 0
    """SAC/TD3/DDPG after a DAgger warm start: keep the actor fixed for this many environment
    steps while the critic learns the warm-started policy's values (an untrained critic would
    otherwise steer the imitated actor away from the oracle)"""
    bc_weight: float = 0.0
    """SAC/TD3/DDPG after a DAgger warm start: weight of a behaviour-cloning term (MSE to the
    oracle's actions on the DAgger data) added to every actor update (0: none)"""
    margin_weight: float = 1.0
    """DQN/D3QN/PER after a DAgger warm start: weight of the large-margin loss on the DAgger data
    kept in every RL update (0: warm start only)"""
    torch_threads: int = 1
    """torch intra-op threads (1: see docs/training.md)"""
    verbose: int = 0
    """SB3 verbosity (0, 1, 2)"""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise TrainError(f"algo: must be one of {', '.join(ALGOS)}, got {self.algo!r}")
        if self.steps < 0 or self.episodes < 0:
            raise TrainError(f"steps/episodes: must be >= 0, got {self.steps}/{self.episodes}")
        self._apply_hparam_set()
        if not 1 <= self.n_envs <= 1024:
            raise TrainError(f"n_envs: must be in [1, 1024], got {self.n_envs}")
        if self.observation not in OBSERVATIONS:
            raise TrainError(f"observation: must be one of {OBSERVATIONS}, got {self.observation!r}")
        if self.dynamics not in DYNAMICS:
            raise TrainError(f"dynamics: must be one of {DYNAMICS}, got {self.dynamics!r}")
        if self.tracker_kind not in ("cv", "pendulum_ekf"):
            raise TrainError(f"tracker_kind: must be cv or pendulum_ekf, got {self.tracker_kind!r}")
        if not self.seed:
            raise TrainError("seed: give at least one seed")
        if self.omega_range_rad_s and not (len(self.omega_range_rad_s) == 2
                                           and 0.0 <= self.omega_range_rad_s[0]
                                           <= self.omega_range_rad_s[1] <= 10.0):
            raise TrainError(f"omega_range_rad_s: expected LO HI with 0 <= LO <= HI <= 10, got "
                             f"{self.omega_range_rad_s}")
        if any(n <= 0 for n in self.net_arch):
            raise TrainError(f"net_arch: layer sizes must be > 0, got {self.net_arch}")
        if self.checkpoint_every < 0:
            raise TrainError(f"checkpoint_every: must be >= 0, got {self.checkpoint_every}")
        if self.dagger_steps < 0 or not 1 <= self.dagger_rounds <= 1000:
            raise TrainError(f"dagger_steps/dagger_rounds: must be >= 0 / in [1, 1000], got "
                             f"{self.dagger_steps}/{self.dagger_rounds}")
        self._check_fine_tuning()
        if not 1 <= self.torch_threads <= 64:
            raise TrainError(f"torch_threads: must be in [1, 64], got {self.torch_threads}")
        parse_overrides(self.hparam)
        sc = self.resolved_scenario()
        if not spec(self.algo).trains_on(sc.actions):
            kinds = " or ".join(spec(self.algo).actions)
            need = "discrete actions (2D)" if kinds == "discrete" else f"{kinds} actions"
            raise TrainError(f"algo: {self.algo} needs {need}, scenario is {sc.name}")

    def _apply_hparam_set(self) -> None:
        """The hparams set's copies, budget and tracker where not given (frozen: set once)."""
        try:
            defaults = spec(self.algo).run_defaults(self.resolved_scenario(), self.hparams)
        except ValueError as e:
            raise TrainError(str(e)) from None
        for name, value in defaults.items():
            if not getattr(self, name) and not (name == "steps" and self.episodes):
                object.__setattr__(self, name, value)

    def _check_fine_tuning(self) -> None:
        if self.init_from:
            from training.finetune import check_start

            check_start(self.init_from, self.dagger_steps, self.normalize)
        if self.actor_warmup_steps < 0:
            raise TrainError(f"actor_warmup_steps: must be >= 0, got {self.actor_warmup_steps}")
        if not (math.isfinite(self.bc_weight) and self.bc_weight >= 0.0):
            raise TrainError(f"bc_weight: must be a finite number >= 0, got {self.bc_weight}")
        actor_critics = [a for a in CONTINUOUS_ALGOS if not spec(a).on_policy]
        if (self.actor_warmup_steps or self.bc_weight) and (
                self.algo not in actor_critics or not self.dagger_steps):
            raise TrainError("actor_warmup_steps/bc_weight: only for "
                             f"{', '.join(actor_critics)} with --dagger-steps, got algo "
                             f"{self.algo!r}, dagger_steps {self.dagger_steps}")
        if not (math.isfinite(self.margin_weight) and self.margin_weight >= 0.0):
            raise TrainError(f"margin_weight: must be a finite number >= 0, got "
                             f"{self.margin_weight}")

    def resolved_scenario(self) -> Scenario:
        try:
            if self.scenario:
                return Scenario.from_name(self.scenario)
            actions = self.actions or (
                "discrete" if self.dims == "2d" and self.algo in DISCRETE_ALGOS else "continuous"
            )
            return Scenario(dims=self.dims, gates=self.gates, start=self.start,  # type: ignore[arg-type]
                            actions=actions)  # type: ignore[arg-type]
        except ContractError as e:
            raise TrainError(f"scenario: {e}") from None

    def run_id_for(self, seed: int) -> str:
        if self.run_id:
            return self.run_id if len(self.seed) == 1 else f"{self.run_id}_s{seed}"
        name = self.resolved_scenario().name
        if self.course:
            name = f"{name}_{Path(self.course).stem}"
        return default_run_id(name, self.algo, self.observation, seed)

    def budget_steps(self) -> int:
        """Upper bound of environment steps (an episode budget stops earlier, in a callback)."""
        if self.steps:
            return self.steps
        return self.episodes_budget() * contract.MAX_EPISODE_STEPS

    def episodes_budget(self) -> int:
        if self.steps:
            return self.episodes
        return self.episodes or 1000


def default_run_id(scenario: str, algo: str, observation: str, seed: int) -> str:
    return f"{scenario}_{algo}_{observation}_s{seed}"


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["learning_rate=1e-3", "policy_kwargs={\\"net_arch\\": [64]}"]`` -> dict; a value that is
    not JSON stays a string (``activation=tanh``)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise TrainError(f"hparam: expected key=value, got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


# --------------------------------------------------------------------------- pieces


def resolve_hparams(algo: str, dims: str, total_timesteps: int, n_envs: int,
                    choice: str = "default") -> tuple[dict[str, Any], str]:
    """(the registry's constructor kwargs for the ``choice`` set, where they came from). They
    hold live objects (schedules, action noise, torch classes): they go to the constructor as
    they are, and to config.json through :func:`training.algos.fitting.json_safe`."""
    hset = spec(algo).hparam_set(dims, choice)
    return dict(hset.fn(dims, total_timesteps, n_envs)), hset.source


def build_hparams(cfg: TrainConfig) -> tuple[dict[str, Any], str]:
    """The constructor kwargs of a run: the registry's, then --net-arch, then --hparam
    overrides (``policy_kwargs`` merged key by key), then fitted to the budget."""
    sc = cfg.resolved_scenario()
    hp, source = resolve_hparams(cfg.algo, sc.dims, cfg.budget_steps(), cfg.n_envs, cfg.hparams)
    overrides = parse_overrides(cfg.hparam)
    pk = dict(hp.get("policy_kwargs") or {})
    if cfg.net_arch:
        pk["net_arch"] = list(cfg.net_arch)
    pk.update(overrides.pop("policy_kwargs", None) or {})
    if pk:
        hp["policy_kwargs"] = pk
    hp.update(overrides)
    return materialise(fit_to_budget(cfg.algo, hp, cfg.n_envs, cfg.budget_steps())), source


def env_kwargs_for(sc: Scenario, observation: str, dynamics: str, randomise: bool,
                   tracker_kind: str = "cv",
                   omega_range_rad_s: Sequence[float] = (), course: str = "") -> dict[str, Any]:
    """A run's ``kfrl/Gates*-v0`` keyword arguments (config.json's ``env_kwargs``)."""
    # tracker_kind "cv", no ω range and no course are the env defaults: left out so older run
    # configs stay identical.
    extra: dict[str, Any] = {"tracker_kind": tracker_kind} if tracker_kind != "cv" else {}
    if omega_range_rad_s:
        extra["omega_range_rad_s"] = list(omega_range_rad_s)
    if course:
        extra["course"] = course
    return env_kwargs(sc, observation=observation, dynamics=dynamics, randomise=randomise,
                      **extra)


def env_id_for(sc: Scenario) -> str:
    return ENV_IDS[sc.dims]


def make_vec_env(sc: Scenario, options: dict[str, Any], n_envs: int, seed: int) -> GatesVecEnv:
    """The numpy ``GatesVecEnv``: one batched world of ``n_envs`` copies, seeded ``seed..``."""
    venv = GatesVecEnv(num_envs=n_envs, dims=sc.dims, **options)
    venv.seed(seed)
    return venv


# --------------------------------------------------------------------------- driver


@dataclass
class RunResult:
    run_dir: Path
    run_id: str
    seed: int
    total_timesteps: int
    n_episodes: int
    success_rate: float
    wall_time_s: float
    config: dict[str, Any] = field(repr=False, default_factory=dict)


def resolved_config(cfg: TrainConfig, seed: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """(everything a run is trained with, as written to config.json; the live SB3 kwargs)."""
    sc = cfg.resolved_scenario()
    hp, source = build_hparams(cfg)
    import gymnasium
    import stable_baselines3
    import torch

    conf = {
        "algo": cfg.algo,
        "scenario": sc.name,
        "thesis_run": f"{sc.thesis_name}_{cfg.algo.upper()}",
        "run_id": cfg.run_id_for(seed),
        "seed": seed,
        "env_id": env_id_for(sc),
        "env_kwargs": env_kwargs_for(sc, cfg.observation, cfg.dynamics, cfg.randomise,
                                     cfg.tracker_kind, cfg.omega_range_rad_s, cfg.course),
        "observation": cfg.observation,
        "n_envs": cfg.n_envs,
        "budget": {"steps": cfg.steps, "episodes": cfg.episodes_budget(),
                   "max_steps": cfg.budget_steps()},
        "normalize": cfg.normalize,
        "hparams": json_safe(hp),
        "hparams_source": source,
        "policy": json_safe(spec(cfg.algo).hparam_set(sc.dims, cfg.hparams).policy),
        "contract": contract.CONSTANTS.as_dict(),
        "train_args": json_safe(asdict(cfg)),
        "git": git_state(),  # the checkout trained from (kfrl-export copies it to the manifest)
        "versions": {"python": platform.python_version(), "torch": torch.__version__,
                     "stable_baselines3": stable_baselines3.__version__,
                     "gymnasium": gymnasium.__version__, "numpy": np.__version__},
    }
    return conf, hp


@dataclass
class Run:
    """One seed's run while it trains: its config (as config.json has it), env and model."""

    cfg: TrainConfig
    seed: int
    conf: dict[str, Any]
    run_dir: Path
    scenario: Scenario
    venv: Any  # GatesVecEnv, or VecNormalize around it
    model: Any  # the registry class' instance


def _write_config(run_dir: Path, conf: dict[str, Any]) -> None:
    (run_dir / "config.json").write_text(json.dumps(conf, indent=2) + "\n")


def build_run(cfg: TrainConfig, seed: int) -> Run:
    """Resolve the config, write the first config.json (the run has not finished: no ``done``),
    and build the env and the untrained model."""
    import torch
    from stable_baselines3.common.vec_env import VecNormalize

    torch.set_num_threads(cfg.torch_threads)
    conf, hp = resolved_config(cfg, seed)
    run_dir = Path(cfg.out) / conf["run_id"]
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / DONE_MARKER).unlink(missing_ok=True)
    _write_config(run_dir, conf)
    sc = Scenario.from_name(conf["scenario"])
    venv = make_vec_env(sc, conf["env_kwargs"], cfg.n_envs, seed)
    algo_spec = spec(cfg.algo)
    hset = algo_spec.hparam_set(sc.dims, cfg.hparams)
    if hset.shaping:  # the recipe's reward_scale / progress_weight: a wrapper, not kwargs
        venv, hp = shaped(venv, hp)
    if cfg.normalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False)
    model = algo_spec.cls(
        hset.policy, venv, seed=seed, device="cpu", verbose=cfg.verbose,
        tensorboard_log=str(run_dir / "tb") if cfg.tensorboard else None,
        **hp,
    )
    if cfg.init_from:
        from training.finetune import load_initial_weights

        try:
            conf["init_from"] = load_initial_weights(model, cfg.algo, cfg.init_from)
        except TrainError:
            venv.close()
            raise
        _write_config(run_dir, conf)
    return Run(cfg, seed, conf, run_dir, sc, venv, model)


def warm_start(run: Run) -> None:
    """DAgger from the scripted oracle (``--dagger-steps``), then the regulariser that keeps RL
    near the imitation: a margin loss (DQN family) or a fixed actor / BC term (SAC/TD3/DDPG)."""
    cfg = run.cfg
    if not cfg.dagger_steps:
        return
    from training.pretrain import DaggerConfig, dagger_pretrain, regularise_actor, regularise_q

    t_dagger = time.perf_counter()
    run.conf["dagger"], dagger_data = dagger_pretrain(
        run.model, run.scenario, run.conf["env_kwargs"],
        DaggerConfig(steps=cfg.dagger_steps, rounds=cfg.dagger_rounds, seed=run.seed))
    run.conf["dagger"]["wall_time_s"] = round(time.perf_counter() - t_dagger, 3)
    run.model.save(run.run_dir / "model_dagger.zip")
    if cfg.algo in DISCRETE_ALGOS:
        regularise_q(run.model, dagger_data, cfg.margin_weight, seed=run.seed)
    elif cfg.actor_warmup_steps or cfg.bc_weight:
        regularise_actor(run.model, dagger_data, cfg.bc_weight, cfg.actor_warmup_steps,
                         seed=run.seed)


def fit(run: Run, extra_callbacks: Sequence[Any] = ()) -> tuple[EpisodeLogger, float]:
    """``learn`` for the budget; returns the episode logger and the wall time in seconds."""
    from stable_baselines3.common.callbacks import CallbackList, CheckpointCallback

    cfg = run.cfg
    episodes = ScoreLogger(run.run_dir / "episodes.csv", run.seed,
                             max_episodes=0 if cfg.steps else cfg.episodes_budget())
    callbacks: list[Any] = [episodes, *extra_callbacks]
    if cfg.checkpoint_every:
        callbacks.append(CheckpointCallback(max(1, cfg.checkpoint_every // cfg.n_envs),
                                            str(run.run_dir / "checkpoints"), name_prefix="model"))
    t0 = time.perf_counter()
    log.info("training %s (%s, seed %d) for up to %d steps", run.conf["run_id"], cfg.algo,
             run.seed, cfg.budget_steps())
    run.model.learn(total_timesteps=cfg.budget_steps(), callback=CallbackList(callbacks),
                    progress_bar=cfg.progress_bar, tb_log_name="run")
    return episodes, time.perf_counter() - t0


def write_run(run: Run, episodes: EpisodeLogger, wall_s: float) -> RunResult:
    """model.zip (and vecnormalize.pkl), the final config.json with the result, then ``done``."""
    model, conf, run_dir = run.model, run.conf, run.run_dir
    model.save(run_dir / "model.zip")
    if run.cfg.normalize:
        run.venv.save(str(run_dir / "vecnormalize.pkl"))
    run.venv.close()
    conf["result"] = {
        "total_timesteps": int(model.num_timesteps), "n_episodes": episodes.n_episodes,
        "success_rate": episodes.n_success / max(episodes.n_episodes, 1),
        "wall_time_s": round(wall_s, 3),
        "dagger_wall_time_s": conf.get("dagger", {}).get("wall_time_s", 0.0),
        "steps_per_s": round(model.num_timesteps / max(wall_s, 1e-9), 1),
    }
    _write_config(run_dir, conf)
    (run_dir / DONE_MARKER).write_text(time.strftime("%Y-%m-%dT%H:%M:%S%z") + "\n")
    log.info("%s: %d steps, %d episodes, success %.3f, %.1f s", conf["run_id"],
             model.num_timesteps, episodes.n_episodes, conf["result"]["success_rate"], wall_s)
    return RunResult(run_dir, conf["run_id"], run.seed, int(model.num_timesteps),
                     episodes.n_episodes, conf["result"]["success_rate"], wall_s, conf)


def train_one(cfg: TrainConfig, seed: int, extra_callbacks: Sequence[Any] = ()) -> RunResult:
    """Train one seed; returns after writing model.zip, episodes.csv, config.json and ``done``.
    ``extra_callbacks`` (SB3 callbacks) run after the episode logger (benchmarks stop early)."""
    run = build_run(cfg, seed)
    warm_start(run)
    episodes, wall_s = fit(run, extra_callbacks)
    return write_run(run, episodes, wall_s)


def train(cfg: TrainConfig) -> list[RunResult]:
    """Every seed of ``cfg`` in turn."""
    return [train_one(cfg, s) for s in cfg.seed]


def is_done(run_dir: Path) -> bool:
    return (Path(run_dir) / DONE_MARKER).is_file()
