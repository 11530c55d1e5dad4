"""``registry.load_model``: a saved n-step model loads without SB3's misleading warning, and the
loaded replay buffer is still n-step."""

from __future__ import annotations

import warnings
from pathlib import Path

from stable_baselines3 import SAC
from stable_baselines3.common.buffers import NStepReplayBuffer

from training.algos.registry import load_model


def test_an_n_step_model_loads_silently_and_stays_n_step(tmp_path: Path) -> None:
    SAC("MlpPolicy", "Pendulum-v1", n_steps=3, buffer_size=100, learning_starts=10,
        device="cpu").save(tmp_path / "m")
    with warnings.catch_warnings(record=True) as plain:
        warnings.simplefilter("always")
        SAC.load(str(tmp_path / "m.zip"), device="cpu")
    assert any("is ignored because a custom" in str(w.message) for w in plain)  # SB3's own load
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = load_model("sac", str(tmp_path / "m.zip"))
    assert isinstance(model.replay_buffer, NStepReplayBuffer) and model.replay_buffer.n_steps == 3
