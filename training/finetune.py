"""``kfrl-train --init-from RUN``: start a run from another run's policy weights.

What is copied is the whole policy's ``state_dict`` (actor and critic, and the target networks of
SAC, TD3 and DDPG), checked name by name and shape by shape, so the two runs must share the
algorithm's policy class and network (``--net-arch``, the observation's size), and neither run
may normalise its observations (``--normalize``: the statistics are not carried). Two things are
the new run's own, not the source's:

- the Gaussian's log-std of PPO and vecppo (``policy_kwargs.log_std_init`` of the new set):
  fine-tuning usually wants less noise than the run that learnt from scratch (docs/training.md,
  "Fast swings");
- everything outside the policy: optimiser state, replay buffer, step counter, schedules.

The run's config.json records the source (its path, run id and the sha256 of its model.zip),
so ``kfrl-train --from-manifest`` of a fine-tuned policy retrains it from the same file (which
must still be there: the record names it, it does not carry it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from onboard.policy import sha256_bytes
from training.train import TrainError

#: Parameters the new run keeps: its own exploration noise
OWN_PARAMETERS = ("log_std",)


def source_model_zip(source: str) -> Path:
    """``source``'s model.zip: a run directory or the zip itself."""
    path = Path(source)
    zip_path = path / "model.zip" if path.is_dir() else path
    if not zip_path.is_file():
        raise TrainError(f"init_from: {zip_path} not found (give a run directory with a "
                            f"model.zip, or the zip)")
    return zip_path


def check_start(source: str, dagger_steps: int, normalize: bool) -> None:
    """What a run starting from ``source`` must not also have; ``source`` must exist."""
    if dagger_steps:
        raise TrainError("init_from/dagger_steps: give one start, not both")
    if normalize:
        raise TrainError("init_from/normalize: the source's weights expect the observation "
                            "as the source saw it; a fresh VecNormalize would change it")
    source_model_zip(source)


def load_initial_weights(model: Any, algo: str, source: str) -> dict[str, Any]:
    """Copy ``source``'s policy weights into ``model`` (an untrained ``algo`` model) but for
    ``OWN_PARAMETERS``; returns the record for config.json."""
    from training.algos.registry import load_model

    zip_path = source_model_zip(source)
    conf_path = zip_path.parent / "config.json"
    src_conf = json.loads(conf_path.read_text()) if conf_path.is_file() else {}
    if src_conf.get("algo", algo) != algo:
        raise TrainError(f"init_from: {zip_path} is a {src_conf['algo']} run, this one is "
                            f"{algo}")
    if src_conf.get("normalize"):
        raise TrainError(f"init_from: {zip_path} was trained with --normalize: its weights "
                            f"expect its observation statistics, which a new run does not carry")
    src = load_model(algo, str(zip_path)).policy.state_dict()
    own = model.policy.state_dict()
    missing, extra = sorted(set(own) - set(src)), sorted(set(src) - set(own))
    shapes = sorted(k for k in set(own) & set(src) if own[k].shape != src[k].shape)
    if missing or extra or shapes:
        raise TrainError(
            f"init_from: {zip_path}'s policy differs from this run's (same algorithm, network "
            f"and observation needed): missing {missing[:4]}, unexpected {extra[:4]}, "
            f"other shapes {[(k, tuple(src[k].shape), tuple(own[k].shape)) for k in shapes[:4]]}")
    for name in OWN_PARAMETERS:
        if name in own:
            src[name] = own[name]
    model.policy.load_state_dict(src, strict=True)
    return {"path": str(zip_path), "run_id": src_conf.get("run_id", ""),
            "sha256": sha256_bytes(zip_path.read_bytes()),
            "kept_own": [n for n in OWN_PARAMETERS if n in own]}
