"""A run's hyperparameters, from the registry's kwargs to what SB3's constructor and config.json
take: fitted to a tiny budget, JSON-level names materialised as torch classes, and live objects
written to JSON as their names."""

from __future__ import annotations

import copy
import logging
from typing import Any

from training.algos.registry import spec

log = logging.getLogger("training.train")


def fit_to_budget(algo: str, hp: dict[str, Any], n_envs: int, budget_steps: int) -> dict[str, Any]:
    """Shrink what would overrun a tiny budget (a PPO rollout larger than the whole run, a replay
    buffer larger than every transition the run will ever see)."""
    hp = dict(hp)
    if spec(algo).on_policy:
        n_steps = int(hp.get("n_steps", 2048))
        cap = max(8, budget_steps // n_envs)
        if n_steps > cap:
            log.info("%s n_steps %d -> %d (budget %d steps over %d envs)", algo, n_steps, cap,
                     budget_steps, n_envs)
            hp["n_steps"] = cap
        rollout = int(hp.get("n_steps", 2048)) * n_envs
        if int(hp.get("batch_size", 64)) > rollout:
            hp["batch_size"] = rollout
    else:
        buf = int(hp.get("buffer_size", 1_000_000))
        hp["buffer_size"] = max(1000, min(buf, budget_steps + n_envs))
        if int(hp.get("learning_starts", 100)) >= budget_steps:
            hp["learning_starts"] = max(0, budget_steps // 4)
    return hp


def json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if isinstance(obj, float | int | str | bool) or obj is None:
        return obj
    if isinstance(obj, type):
        return f"{obj.__module__}.{obj.__qualname__}"
    return repr(obj)


def materialise(hp: dict[str, Any]) -> dict[str, Any]:
    """JSON-level hparams -> SB3 objects (activation names to torch classes)."""
    hp = copy.deepcopy(hp)
    pk = hp.get("policy_kwargs")
    if isinstance(pk, dict) and isinstance(pk.get("activation_fn"), str):
        from torch import nn

        name = pk["activation_fn"].rsplit(".", 1)[-1]
        pk["activation_fn"] = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU}.get(
            name.lower(), getattr(nn, name, nn.ReLU))
    return hp
