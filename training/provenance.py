"""Where a policy came from: the training record ``kfrl-export`` puts in the manifest, and the
way back (``kfrl-train --from-manifest``).

The manifest's ``training`` entry holds the run's whole ``config.json`` (every resolved option,
the hparams, the env options, the seed, the library versions and, after training, the result
with its wall time; since this module, also the git state the run was trained from), plus,
lifted out for a reader: the seed(s), the git commit and whether the tree was dirty, the training
wall time and the versions of torch, SB3, onnx, numpy and gymnasium. ``export`` records the git
state and versions at export time beside it. An export from a bare checkpoint (no config.json)
has no training entry, and ``--from-manifest`` refuses it rather than guess.

``kfrl-train --from-manifest M`` starts from the run's ``train_args`` (``TrainConfig`` as it
was), for its one seed, under the run id ``<run_id>_repro`` so the original run directory is not
overwritten; any flag given on the command line overrides the recorded value.

The git state comes from ``git`` run in this checkout (a ``None`` commit when git or the
repository is missing, e.g. an installed wheel): a record never fails an export or a training.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import subprocess
import typing
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
#: The training entry's format; a reader refuses another.
TRAINING_RECORD_FORMAT = "kfrl-training-record/1"
REPRO_SUFFIX = "_repro"


class ProvenanceError(ValueError):
    """A manifest cannot be turned back into a training run; the message says why."""


def git_state(repo: Path = REPO_ROOT) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the checkout at ``repo``."""

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(repo), *args], capture_output=True,
                                 text=True, timeout=10, check=True)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout

    commit = git("rev-parse", "HEAD")
    if commit is None:
        return {"commit": None, "dirty": None}
    # Untracked files count: a new module the run imported is part of what it ran.
    status = git("status", "--porcelain")
    return {"commit": commit.strip(), "dirty": None if status is None else bool(status.strip())}


def library_versions() -> dict[str, str]:
    """The versions a policy's numbers depend on (imported here, so call it where they load)."""
    import gymnasium
    import numpy
    import onnx
    import stable_baselines3
    import torch

    return {"python": platform.python_version(), "torch": torch.__version__,
            "stable_baselines3": stable_baselines3.__version__, "onnx": onnx.__version__,
            "numpy": numpy.__version__, "gymnasium": gymnasium.__version__}


def training_record(run_config: dict[str, Any] | None) -> dict[str, Any] | None:
    """The manifest's ``training`` entry for a run's config.json (None: no config known)."""
    if not run_config:
        return None
    result = run_config.get("result") or {}
    train_args = run_config.get("train_args") or {}
    return {
        "format": TRAINING_RECORD_FORMAT,
        "run_id": run_config.get("run_id"),
        "seed": run_config.get("seed"),
        "seeds": train_args.get("seed", [run_config.get("seed")]),
        "git": run_config.get("git", {"commit": None, "dirty": None}),
        "wall_time_s": result.get("wall_time_s"),
        "total_timesteps": result.get("total_timesteps"),
        "versions": run_config.get("versions", {}),
        "config": run_config,
    }


def export_record(model_zip: Path | None = None) -> dict[str, Any]:
    """The checkpoint, git state and versions at export time (the manifest's ``export``
    entry); the checkpoint says which of a run's models the file is (model.zip, or one of its
    ``checkpoints/``)."""
    return {"model": None if model_zip is None else str(model_zip), "git": git_state(),
            "versions": library_versions()}


def add_to_manifest(manifest_path: Path, run_config: dict[str, Any] | None,
                    model_zip: Path | None = None) -> None:
    """Add the ``training`` (when known) and ``export`` entries to a written manifest. The
    daemon's check reads only its own keys (sha256, size, metadata), so these ride along."""
    manifest = json.loads(manifest_path.read_text())
    record = training_record(run_config)
    if record is not None:
        manifest["training"] = record
    manifest["export"] = export_record(model_zip)
    manifest_path.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")


def train_args_from_manifest(path: Path) -> dict[str, Any]:
    """``TrainConfig`` keyword arguments that reproduce the run a manifest records (one seed,
    run id ``<run_id>_repro``); ``ProvenanceError`` for a manifest that cannot say."""
    from training.train import TrainConfig

    try:
        manifest = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ProvenanceError(f"{path}: cannot read the manifest: {e}") from None
    record = manifest.get("training") if isinstance(manifest, dict) else None
    if not isinstance(record, dict) or not isinstance(record.get("config"), dict):
        raise ProvenanceError(
            f"{path}: the manifest records no training config (exported before kfrl-export "
            "recorded one, or from a bare checkpoint without config.json): nothing to reproduce")
    if record.get("format") != TRAINING_RECORD_FORMAT:
        raise ProvenanceError(f"{path}: training record format {record.get('format')!r}, "
                              f"expected {TRAINING_RECORD_FORMAT!r}")
    conf = record["config"]
    args = conf.get("train_args")
    if not isinstance(args, dict):
        raise ProvenanceError(f"{path}: the training config has no train_args")
    hints = typing.get_type_hints(TrainConfig)
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(args) - names)
    if unknown:
        raise ProvenanceError(f"{path}: the training config has options this kfrl-train does "
                              f"not know: {', '.join(unknown)}")
    out = {k: tuple(v) if typing.get_origin(hints[k]) is tuple else v for k, v in args.items()}
    out["seed"] = (int(conf["seed"]),)
    out["run_id"] = str(conf["run_id"]) + REPRO_SUFFIX
    return out
