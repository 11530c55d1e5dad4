"""``kfrl-export``: an SB3 checkpoint -> one self-contained ONNX file + a sidecar manifest.

    kfrl-export runs/<run_id> -o policy.onnx
    kfrl-export model.zip --scenario 3d-RSP_DG-continuous --algo sac -o policy.onnx

The graph maps a *raw* contract observation (float32 ``[1, obs_dim]``, named ``obs``) to what
the daemon needs, so ``onboard.policy`` never has to know about SB3:

- SAC/TD3/DDPG: the deterministic actor, tanh squashing and SB3's rescaling from [-1, 1] to the
  action Box (identity for our spaces, kept so a different Box stays correct) -> ``action``.
- PPO: the distribution's mean clipped to the Box (what ``predict(deterministic=True)`` returns);
  for a discrete PPO the argmax of the logits.
- DQN family (incl. ``training.algos`` D3QN/PERDQN): ``q_values`` and their argmax ``action``
  (int64 ``[1]``).
- A run trained under ``VecNormalize`` has its observation normalisation (mean, var, epsilon,
  clip) folded in front of the network.

Which of these an algorithm gets is its registry entry's export head (``training.algos.registry``;
the graphs are in ``training.export_graph``).

The contract (``onboard.contract.metadata``), algorithm, tracker settings, run id and exporter
version go into ``metadata_props``; the manifest (``onboard.policy.write_manifest``) adds the
sha256, size and the parity results, and ``training.provenance`` the training record (the run's
whole config.json, seeds, git state, wall time, versions) that ``kfrl-train --from-manifest``
reads back. Parity: torch vs onnxruntime on uniform random observations
and on observations from the run's environment; a mismatch deletes the output and exits 1, and
so does (with exit 2) an environment that cannot be built: an export is never reported ok on
random observations alone (``--n-env-obs 0`` skips that part on purpose, and the manifest says
so).

Exit codes: 0 exported, 1 parity mismatch, 2 bad input (missing files, unknown algorithm, ...).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import logging
import pickle
import sys
import warnings
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import onnx
import torch
from torch import nn

from onboard import contract
from onboard.contract import Scenario
from onboard.policy import (
    INPUT_NAME,
    OnnxPolicy,
    PolicyError,
    build_manifest,
    write_manifest,
)
from training import envs, provenance
from training.algos.registry import ALGO_SPECS, spec
from training.algos.registry import load_model as load_saved_model
from training.export_graph import ExportError, ObsStats, build_module

log = logging.getLogger(__name__)

EXPORTER_VERSION = "kfrl-export/1"
OPSET = 17

class ParityError(RuntimeError):
    """torch and onnxruntime disagree; the message carries the failed parity report (the CLI
    prints it and exits 1)."""


@dataclass(frozen=True)
class ExportConfig:
    """One export. Paths are resolved by :func:`resolve_source`."""

    model_zip: Path
    output: Path
    scenario: Scenario
    algo: str
    run_id: str = ""
    #: the thesis' run name from the training config, e.g. ``RSP_DG_SAC``
    thesis_run: str = ""
    vecnormalize: Path | None = None
    #: the env the run trained on (config.json), used for the environment part of parity
    env_id: str | None = None
    env_kwargs: dict[str, Any] | None = None
    #: the run's whole config.json (None for a bare checkpoint): the manifest's training record
    run_config: dict[str, Any] | None = None
    dynamic_batch: bool = False
    #: uniform random observations in the observation Box for the parity check
    n_random_obs: int = 10_000
    #: observations from the run's ``kfrl/Gates*-v0`` for the parity check (0: skip that part)
    n_env_obs: int = 1_000
    #: continuous outputs / Q-values: max |torch - onnxruntime| allowed
    atol: float = 1e-5
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n_random_obs < 0:
            raise ExportError(f"n_random_obs: must be >= 0, got {self.n_random_obs}")
        if self.n_env_obs < 0:
            raise ExportError(f"n_env_obs: must be >= 0, got {self.n_env_obs}")
        if not 0.0 < self.atol <= 1e-2:
            raise ExportError(f"atol: must be in (0, 1e-2], got {self.atol}")


# --------------------------------------------------------------------------- loading


def _zip_policy_module(model_zip: Path) -> str:
    """The policy class' module from the SB3 zip's ``data`` JSON (no unpickling needed)."""
    try:
        with zipfile.ZipFile(model_zip) as zf:
            data = json.loads(zf.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise ExportError(f"{model_zip}: not an SB3 checkpoint: {e}") from None
    return str(data.get("policy_class", {}).get("__module__", ""))


def infer_algo(model_zip: Path) -> str:
    """``stable_baselines3.sac.policies`` -> ``sac``: the registry's SB3 algorithm whose package
    holds the zip's policy class (custom DQN subclasses give ``dqn``)."""
    module = _zip_policy_module(model_zip)
    for name, algo_spec in ALGO_SPECS.items():
        package = algo_spec.cls.__module__.rpartition(".")[0]  # stable_baselines3.sac
        if package.startswith("stable_baselines3.") and module.startswith(package + "."):
            return name
    raise ExportError(f"{model_zip}: cannot infer the algorithm from policy module {module!r}; "
                      "pass --algo")


def load_model(model_zip: Path, algo: str) -> Any:
    try:
        cls = spec(algo).cls
    except ValueError as e:
        raise ExportError(str(e)) from None
    try:
        return load_saved_model(algo, str(model_zip))
    except Exception as e:  # SB3 raises anything from zipfile to pickle errors
        raise ExportError(f"{model_zip}: cannot load as {cls.__name__}: {e}") from e


def load_obs_normalization(path: Path) -> ObsStats | None:
    """(mean, var, epsilon, clip) from a saved ``VecNormalize``, or None if it does not
    normalise observations. The pickle comes from our own training run (trusted input)."""
    try:
        with path.open("rb") as f:
            vn = pickle.load(f)
    except Exception as e:
        raise ExportError(f"{path}: cannot load VecNormalize: {e}") from e
    if not getattr(vn, "norm_obs", True):
        return None
    rms = vn.obs_rms
    if isinstance(rms, dict):
        raise ExportError(f"{path}: dict observation spaces are not part of the contract")
    return (np.asarray(rms.mean, dtype=np.float64), np.asarray(rms.var, dtype=np.float64),
            float(vn.epsilon), float(vn.clip_obs))


def _find_config(start: Path) -> tuple[dict[str, Any], Path] | None:
    """The run's config.json and its directory: next to the checkpoint, or up to two levels up
    (``runs/<id>/checkpoints/model_1000_steps.zip``)."""
    for d in (start, start.parent, start.parent.parent):
        cfg = d / "config.json"
        if cfg.is_file():
            try:
                parsed = json.loads(cfg.read_text())
            except json.JSONDecodeError as e:
                raise ExportError(f"{cfg}: not valid JSON: {e}") from None
            if not isinstance(parsed, dict):
                raise ExportError(f"{cfg}: expected a JSON object")
            return parsed, d
    return None


def _find_vecnormalize(model_zip: Path, run_dir: Path | None, cfg: dict[str, Any],
                       explicit: Path | None) -> Path | None:
    if explicit is not None:
        if not explicit.is_file():
            raise ExportError(f"{explicit}: VecNormalize statistics not found")
        return explicit
    candidates = [model_zip.parent / "vecnormalize.pkl"]
    # The run's final statistics belong to the run's final model only, not to a checkpoint.
    if run_dir is not None and model_zip.resolve() == (run_dir / "model.zip").resolve():
        candidates.append(run_dir / "vecnormalize.pkl")
    for c in candidates:
        if c.is_file():
            return c
    if cfg.get("normalize"):
        raise ExportError(
            f"{model_zip}: the run was trained with normalize=true but no vecnormalize.pkl was "
            f"found at {', '.join(map(str, candidates))}; pass --vecnormalize PATH"
        )
    return None


def resolve_source(
    source: Path, output: Path, scenario: str | None = None, algo: str | None = None,
    vecnormalize: Path | None = None, **kw: Any,
) -> ExportConfig:
    """A run directory (config.json + model.zip [+ vecnormalize.pkl]) or a .zip (bare, or inside
    a run directory). ``scenario``/``algo`` override the run's config.json."""
    if source.is_dir():
        model_zip = source / "model.zip"
        found = _find_config(source)
        if found is None or found[1] != source:
            raise ExportError(f"{source}: run directory without config.json")
    elif source.is_file():
        model_zip = source
        found = _find_config(source.parent)
    else:
        raise ExportError(f"{source}: no such run directory or checkpoint")
    if not model_zip.is_file():
        raise ExportError(f"{model_zip}: checkpoint not found")
    cfg, run_dir = found if found is not None else ({}, None)
    scenario_name = scenario or cfg.get("scenario")
    if not scenario_name:
        raise ExportError(f"{source}: scenario unknown: pass --scenario (e.g. 3d-RSP_DG-continuous)")
    try:
        sc = Scenario.from_name(str(scenario_name))
    except contract.ContractError as e:
        raise ExportError(str(e)) from None
    algo_name = algo or cfg.get("algo") or infer_algo(model_zip)
    env_kwargs = cfg.get("env_kwargs")
    return ExportConfig(
        model_zip=model_zip, output=output, scenario=sc, algo=str(algo_name).lower(),
        run_id=str(cfg.get("run_id", model_zip.stem)),
        thesis_run=str(cfg.get("thesis_run", "")),
        vecnormalize=_find_vecnormalize(model_zip, run_dir, cfg, vecnormalize),
        env_id=cfg.get("env_id") if scenario is None else None,
        env_kwargs=env_kwargs if isinstance(env_kwargs, dict) and scenario is None else None,
        run_config=cfg or None,
        **kw,
    )


def tracker_settings(scenario: Scenario, env_kwargs: dict[str, Any] | None) -> dict[str, str]:
    """The tracker the run's env fed the policy with: its kind and settings as JSON. The daemon
    builds the same tracker from these, so a policy never flies on an estimator it was not
    trained with."""
    from training.envs.core import tracker_config, uses_pendulum_ekf
    from training.envs.options import make_config

    kwargs = dict(env_kwargs or {})
    kwargs.setdefault("dims", scenario.dims)
    kwargs.setdefault("gates", scenario.gates)
    kwargs.setdefault("start", scenario.start)
    kwargs.setdefault("actions", scenario.actions)
    env_cfg = make_config(**{k: v for k, v in kwargs.items() if k in envs.ENV_OPTIONS})
    out = {
        "kfrl.tracker_kind": "pendulum_ekf" if uses_pendulum_ekf(env_cfg) else "cv",
        "kfrl.tracker_config": json.dumps(
            dataclasses.asdict(tracker_config(env_cfg)), sort_keys=True
        ),
    }
    if out["kfrl.tracker_kind"] == "pendulum_ekf":
        from onboard.estimation import PendulumEKFConfig

        out["kfrl.pendulum_ekf_config"] = json.dumps(
            dataclasses.asdict(PendulumEKFConfig()), sort_keys=True
        )
    return out


def export_metadata(cfg: ExportConfig, normalized: bool) -> dict[str, str]:
    meta = contract.metadata(cfg.scenario)
    meta.update({
        "kfrl.algo": cfg.algo,
        "kfrl.run_id": cfg.run_id,
        "kfrl.thesis_run": cfg.thesis_run,
        "kfrl.thesis_scenario": cfg.scenario.thesis_name,
        "kfrl.exporter_version": EXPORTER_VERSION,
        "kfrl.obs_normalization": "vecnormalize" if normalized else "none",
        "kfrl.torch_version": torch.__version__,
    })
    meta.update(tracker_settings(cfg.scenario, cfg.env_kwargs))
    return meta


def write_onnx(module: nn.Module, output_names: list[str], cfg: ExportConfig,
               meta: dict[str, str]) -> None:
    dummy = torch.zeros((1, cfg.scenario.obs_dim), dtype=torch.float32)
    dynamic_axes = None
    if cfg.dynamic_batch:
        dynamic_axes = {INPUT_NAME: {0: "batch"}, **{n: {0: "batch"} for n in output_names}}
    buf = io.BytesIO()
    # The legacy (TorchScript) exporter: one in-memory protobuf with the weights inside, no
    # dynamo side file (.onnx.data) to forget when the model is copied to the drone.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (DeprecationWarning, FutureWarning, UserWarning))
        torch.onnx.export(
            module, (dummy,), buf, dynamo=False, opset_version=OPSET,
            input_names=[INPUT_NAME], output_names=output_names, dynamic_axes=dynamic_axes,
            do_constant_folding=True,
        )
    proto = onnx.load_from_string(buf.getvalue())
    del proto.metadata_props[:]
    for k, v in sorted(meta.items()):
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    proto.producer_name = EXPORTER_VERSION
    onnx.checker.check_model(proto)
    cfg.output.parent.mkdir(parents=True, exist_ok=True)
    cfg.output.write_bytes(proto.SerializeToString())
    side = cfg.output.with_name(cfg.output.name + ".data")
    if side.exists():
        raise ExportError(f"{side}: external weight file was written; the export must be one file")


# --------------------------------------------------------------------------- parity


def env_observations(scenario: Scenario, n: int, act: Callable[[np.ndarray], Any], seed: int,
                     env_id: str | None = None,
                     env_kwargs: dict[str, Any] | None = None) -> np.ndarray:
    """``n`` observations from the run's env (default ``kfrl/Gates{2,3}D-v0`` with the
    scenario's options) flown by ``act``. An env that cannot be built, or whose observations do
    not fit the scenario, is an ``ExportError``: the parity check would not have run."""
    env_id = env_id or envs.ENV_IDS[scenario.dims]
    options = envs.env_kwargs(scenario) if env_kwargs is None else env_kwargs
    try:
        env = gym.make(env_id, **options)
    except (TypeError, ValueError, gym.error.Error) as e:  # unknown option, bad value, bad id
        raise ExportError(f"environment parity check cannot run: {env_id} with {options}: "
                          f"{e}") from e
    try:
        if env.observation_space.shape != (scenario.obs_dim,):
            raise ExportError(f"environment parity check cannot run: {env_id} observes shape "
                              f"{env.observation_space.shape}, scenario {scenario.name} needs "
                              f"({scenario.obs_dim},)")
        out = np.zeros((n, scenario.obs_dim), dtype=np.float32)
        obs, _ = env.reset(seed=seed)
        for i in range(n):
            out[i] = obs
            obs, _r, terminated, truncated, _ = env.step(act(np.asarray(obs, np.float32)))
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    return out


def _torch_outputs(module: nn.Module, obs: np.ndarray) -> list[np.ndarray]:
    with torch.inference_mode():
        out = module(torch.as_tensor(obs, dtype=torch.float32))
    outs = out if isinstance(out, tuple) else (out,)
    return [o.numpy() for o in outs]


def _ort_outputs(policy: OnnxPolicy, obs: np.ndarray) -> list[np.ndarray]:
    """Row by row through the exact runtime the daemon uses (fixed batch 1)."""
    sc = policy.scenario
    act = np.zeros((len(obs),), np.int64) if policy.discrete else np.zeros(
        (len(obs), sc.act_dim), np.float32)
    q = np.zeros((len(obs), sc.act_dim), np.float32)
    has_q = hasattr(policy, "q_values")
    for i, row in enumerate(obs):
        act[i] = policy.act(row)
        if has_q:
            q[i] = policy.q_values[0]
    return [act, q] if has_q else [act]


def compare(module: nn.Module, policy: OnnxPolicy, obs: np.ndarray, atol: float,
            discrete: bool) -> dict[str, Any]:
    ref = _torch_outputs(module, obs)
    got = _ort_outputs(policy, obs)
    res: dict[str, Any] = {"n": len(obs)}
    if discrete:
        res["argmax_mismatches"] = int(np.sum(ref[0].reshape(-1) != got[0]))
        if len(ref) > 1:
            res["q_max_abs_diff"] = float(np.max(np.abs(ref[1] - got[1]), initial=0.0))
        res["ok"] = res["argmax_mismatches"] == 0 and res.get("q_max_abs_diff", 0.0) <= atol
    else:
        res["max_abs_diff"] = float(np.max(np.abs(ref[0] - got[0]), initial=0.0))
        res["ok"] = res["max_abs_diff"] <= atol
    return res


def parity_check(module: nn.Module, cfg: ExportConfig) -> dict[str, Any]:
    sc = cfg.scenario
    # The manifest is written only after parity passes; check the file against one in memory.
    manifest = build_manifest(cfg.output.read_bytes(), cfg.output.name, {}, {})
    policy = OnnxPolicy(cfg.output, manifest=manifest, expected_scenario=sc)
    rng = np.random.default_rng(cfg.seed)
    # The observation Box of the contract is [-1, 1]^obs_dim.
    random_obs = rng.uniform(-1.0, 1.0, size=(cfg.n_random_obs, sc.obs_dim)).astype(np.float32)
    discrete = sc.actions == "discrete"
    report: dict[str, Any] = {"atol": cfg.atol, "random": compare(module, policy, random_obs,
                                                                   cfg.atol, discrete)}

    def act(o: np.ndarray) -> Any:
        a = policy.act(o)
        return a if discrete else np.asarray(a, dtype=np.float32)

    if cfg.n_env_obs:
        env_obs = env_observations(sc, cfg.n_env_obs, act, cfg.seed, cfg.env_id, cfg.env_kwargs)
        report["env"] = compare(module, policy, env_obs, cfg.atol, discrete)
    else:
        report["env"] = {"skipped": "n_env_obs is 0"}
    report["ok"] = bool(report["random"]["ok"] and report["env"].get("ok", True))
    return report


# --------------------------------------------------------------------------- driver


def export(cfg: ExportConfig) -> dict[str, Any]:
    """Export, check parity, write the manifest. Returns the parity report; raises ParityError
    (output removed) or ExportError. A contract-v2 run goes to ``export_v2``."""
    from training import export_v2

    if export_v2.is_v2(cfg.env_kwargs):
        return export_v2.export_v2(cfg)
    model = load_model(cfg.model_zip, cfg.algo)
    stats = load_obs_normalization(cfg.vecnormalize) if cfg.vecnormalize is not None else None
    module, output_names = build_module(model, cfg.algo, cfg.scenario, cfg.model_zip, stats)
    meta = export_metadata(cfg, normalized=module.norm is not None)
    return write_checked(cfg, module, output_names, cfg, meta, lambda: parity_check(module, cfg))


def write_checked(cfg: ExportConfig, module: nn.Module, output_names: list[str], shape: Any,
                  meta: dict[str, str], parity: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """Write the ONNX file (``shape``: what ``write_onnx`` reads of the scenario), run
    ``parity`` on it, then write the manifest with the training record. On a failed parity no
    manifest is written, and no unchecked model is left where the daemon would look."""
    write_onnx(module, output_names, shape, meta)
    try:
        report = parity()
        if not report["ok"]:
            raise ParityError(f"parity check failed: {json.dumps(report)}")
    except (ParityError, ExportError):
        with contextlib.suppress(FileNotFoundError):
            cfg.output.unlink()
        raise
    provenance.add_to_manifest(write_manifest(cfg.output, meta, report), cfg.run_config,
                               cfg.model_zip)
    return report


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="kfrl-export", description=__doc__.split("\n\n")[0])
    p.add_argument("source", type=Path, help="run directory (config.json + model.zip) or .zip")
    p.add_argument("-o", "--output", type=Path, default=Path("policy.onnx"))
    p.add_argument("--scenario", help="Scenario.name, e.g. 3d-RSP_DG-continuous (bare .zip)")
    p.add_argument("--algo", help=f"{', '.join(ALGO_SPECS)} (bare .zip)")
    p.add_argument("--vecnormalize", type=Path, help="VecNormalize statistics (.pkl) to fold in")
    p.add_argument("--dynamic-batch", action="store_true", help="symbolic batch dimension")
    p.add_argument("--n-random-obs", type=int, default=10_000)
    p.add_argument("--n-env-obs", type=int, default=1_000)
    p.add_argument("--atol", type=float, default=1e-5)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = _parse(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    torch.set_num_threads(1)  # small graphs on shared cores: one thread (docs/training.md)
    try:
        cfg = resolve_source(
            args.source, args.output, scenario=args.scenario, algo=args.algo,
            vecnormalize=args.vecnormalize,
            dynamic_batch=args.dynamic_batch, n_random_obs=args.n_random_obs,
            n_env_obs=args.n_env_obs, atol=args.atol, seed=args.seed,
        )
        report = export(cfg)
    except ParityError as e:
        print(f"kfrl-export: {e}", file=sys.stderr)
        return 1
    except (ExportError, PolicyError, OSError) as e:
        print(f"kfrl-export: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"output": str(cfg.output), "scenario": cfg.scenario.name,
                      "algo": cfg.algo, "parity": report}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
