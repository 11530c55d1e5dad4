"""``kfrl-export`` for contract-v2 runs (issue 12): the same graph, v2 metadata, v2 parity.

A run is v2 when its env options resolve to contract v2 (``course`` random, a bundled name, or
a course that needs v2 geometry; ``training.envs.options.resolve_course``). Its ONNX file gets
``onboard.contract_v2.metadata`` (``kfrl.contract_version = kfrl-contract/2``, the 13-dim
gate-frame layout, the yaw rule) plus the exporter's own keys and the tracker settings, so the
daemon can refuse a v1/v2 mismatch. The parity runs the file through onnxruntime directly, batch
1, row by row, as the daemon would; the environment part flies the v2 env the run trained on.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import onnxruntime as ort
import torch

from onboard import contract_v2
from onboard.contract import Scenario
from onboard.policy import INPUT_NAME
from training import envs
from training.envs.core import V2_FOV_GRACE_S
from training.export_graph import ExportError, build_module


@dataclass(frozen=True)
class V2Shape:
    """A scenario as contract v2 shapes it (what ``build_module`` and ``write_onnx`` read):
    the v1 scenario's name, 13 observations, 3 continuous actions."""

    base: Scenario
    obs_dim: int = contract_v2.OBS_DIM
    act_dim: int = contract_v2.ACT_DIM
    actions: str = "continuous"

    @property
    def name(self) -> str:
        return self.base.name

    @property
    def dims(self) -> str:
        return self.base.dims

    @property
    def thesis_name(self) -> str:
        return self.base.thesis_name


def is_v2(env_kwargs: dict[str, Any] | None) -> bool:
    """Whether a run's env options fly contract v2."""
    from training.envs.options import resolve_course

    kw = env_kwargs or {}
    if "course" not in kw and "contract" not in kw:
        return False
    return resolve_course(kw.get("course"), kw.get("contract"))[1] == "v2"


def metadata_v2(cfg: Any, normalized: bool) -> dict[str, str]:
    """contract_v2.metadata plus the exporter's keys and the tracker the env ran."""
    from training.export import EXPORTER_VERSION, tracker_settings

    course = str((cfg.env_kwargs or {}).get("course", ""))
    meta = contract_v2.metadata(cfg.scenario.name, course)
    meta.update({
        "kfrl.algo": cfg.algo,
        "kfrl.run_id": cfg.run_id,
        "kfrl.thesis_run": cfg.thesis_run,
        "kfrl.exporter_version": EXPORTER_VERSION,
        "kfrl.obs_normalization": "vecnormalize" if normalized else "none",
        "kfrl.torch_version": torch.__version__,
        "kfrl.fov_grace_s": repr(float((cfg.env_kwargs or {}).get("fov_grace_s",
                                                                   V2_FOV_GRACE_S))),
    })
    meta.update(tracker_settings(cfg.scenario, cfg.env_kwargs))
    return meta


def _ort_act(session: ort.InferenceSession, obs: np.ndarray) -> np.ndarray:
    """Row by row at batch 1 (the daemon's shape)."""
    out = np.zeros((len(obs), contract_v2.ACT_DIM), np.float32)
    for i, row in enumerate(obs):
        out[i] = session.run(None, {INPUT_NAME: row[None, :].astype(np.float32)})[0][0]
    return out


def _compare(module: torch.nn.Module, session: ort.InferenceSession, obs: np.ndarray,
             atol: float) -> dict[str, Any]:
    with torch.inference_mode():
        ref = module(torch.as_tensor(obs, dtype=torch.float32))
    ref = (ref[0] if isinstance(ref, tuple) else ref).numpy()
    diff = float(np.max(np.abs(ref - _ort_act(session, obs)), initial=0.0))
    return {"n": len(obs), "max_abs_diff": diff, "ok": diff <= atol}


def env_observations_v2(n: int, session: ort.InferenceSession, seed: int,
                        env_kwargs: dict[str, Any]) -> np.ndarray:
    """``n`` observations of the run's v2 env flown by the exported file."""
    try:
        env = gym.make(envs.ENV_IDS["3d"], **env_kwargs)
    except (TypeError, ValueError, gym.error.Error) as e:
        raise ExportError(f"environment parity check cannot run: {env_kwargs}: {e}") from e
    try:
        if env.observation_space.shape != (contract_v2.OBS_DIM,):
            raise ExportError(f"environment parity check cannot run: the env observes "
                              f"{env.observation_space.shape}, contract v2 needs "
                              f"({contract_v2.OBS_DIM},)")
        out = np.zeros((n, contract_v2.OBS_DIM), dtype=np.float32)
        obs, _ = env.reset(seed=seed)
        for i in range(n):
            out[i] = obs
            act = _ort_act(session, np.asarray(obs, np.float32)[None, :])[0]
            obs, _r, terminated, truncated, _ = env.step(act)
            if terminated or truncated:
                obs, _ = env.reset()
    finally:
        env.close()
    return out


def parity_v2(module: torch.nn.Module, cfg: Any) -> dict[str, Any]:
    session = ort.InferenceSession(str(cfg.output), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(cfg.seed)
    random_obs = rng.uniform(-1.0, 1.0, size=(cfg.n_random_obs, contract_v2.OBS_DIM))
    report: dict[str, Any] = {"atol": cfg.atol, "contract": contract_v2.CONTRACT_VERSION,
                              "random": _compare(module, session, random_obs.astype(np.float32),
                                                 cfg.atol)}
    if cfg.n_env_obs:
        env_obs = env_observations_v2(cfg.n_env_obs, session, cfg.seed, cfg.env_kwargs or {})
        report["env"] = _compare(module, session, env_obs, cfg.atol)
    else:
        report["env"] = {"skipped": "n_env_obs is 0"}
    report["ok"] = bool(report["random"]["ok"] and report["env"].get("ok", True))
    return report


def export_v2(cfg: Any) -> dict[str, Any]:
    """``training.export.export`` for a v2 run (``cfg`` an ``ExportConfig``)."""
    from training.export import load_model, load_obs_normalization, write_checked

    if cfg.algo not in ("ppo", "vecppo", "sac", "td3", "ddpg"):
        raise ExportError(f"algo: contract v2 has continuous actions, got {cfg.algo!r}")
    shaped_cfg = dataclasses.replace(cfg, scenario=V2Shape(cfg.scenario))
    model = load_model(cfg.model_zip, cfg.algo)
    stats = load_obs_normalization(cfg.vecnormalize) if cfg.vecnormalize is not None else None
    module, output_names = build_module(model, cfg.algo, shaped_cfg.scenario, cfg.model_zip,
                                        stats)
    meta = metadata_v2(cfg, normalized=module.norm is not None)
    return write_checked(cfg, module, output_names, shaped_cfg, meta,
                         lambda: parity_v2(module, cfg))
