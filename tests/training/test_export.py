"""kfrl-export round trips: tiny SB3 checkpoints -> ONNX -> OnnxPolicy must act like SB3's own
``predict(deterministic=True)`` (after VecNormalize when the run used it)."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from onboard.contract import Scenario
from onboard.policy import OnnxPolicy, manifest_path_for
from training import export
from training.algos.registry import algo_class

torch.set_num_threads(1)

SC_3D = Scenario("3d", "dynamic", "random", "continuous")  # obs 5, act 3
SC_2D = Scenario("2d", "static", "fixed", "discrete")  # obs 2, 4 moves
SMALL_NET = {"net_arch": [16, 16]}


class TinyEnv(gym.Env):
    """The contract's spaces with a trivial reward (move towards the observed offset), so a few
    hundred steps produce non-trivial weights."""

    metadata = {"render_modes": []}  # noqa: RUF012

    def __init__(self, scenario: Scenario, obs_offset: float = 0.0) -> None:
        self.scenario = scenario
        self.obs_offset = obs_offset  # VecNormalize must have something to fold in
        self.observation_space = spaces.Box(-1.0, 1.0, (scenario.obs_dim,), np.float32)
        if scenario.actions == "discrete":
            self.action_space: spaces.Space = spaces.Discrete(scenario.act_dim)
        else:
            self.action_space = spaces.Box(-1.0, 1.0, (scenario.act_dim,), np.float32)
        self._t = 0

    def _obs(self) -> np.ndarray:
        o = self.np_random.uniform(-0.5, 0.5, self.scenario.obs_dim) * 0.5 + self.obs_offset
        return np.clip(o, -1, 1).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        self._last = self._obs()
        return self._last, {}

    def step(self, action):
        self._t += 1
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        reward = float(-np.sum(np.abs(self._last[: a.size] - a[: self._last.size])))
        self._last = self._obs()
        return self._last, reward, False, self._t >= 50, {}


def _train(algo: str, scenario: Scenario, out_dir: Path, *, vecnormalize: bool = False) -> Path:
    """Write a run directory like the training CLI's: config.json, model.zip[, vecnormalize.pkl]."""
    out_dir.mkdir(parents=True, exist_ok=True)
    venv = DummyVecEnv([lambda: TinyEnv(scenario, obs_offset=0.3 if vecnormalize else 0.0)])
    if vecnormalize:
        venv = VecNormalize(venv, norm_obs=True, norm_reward=False, clip_obs=5.0)
    kw: dict = {"policy_kwargs": dict(SMALL_NET), "seed": 1, "device": "cpu"}
    if algo in ("sac", "td3", "ddpg"):
        kw.update(learning_starts=50, batch_size=32, train_freq=4, buffer_size=1000)
    elif algo == "ppo":
        kw.update(n_steps=64, batch_size=32, n_epochs=2)
    else:
        kw.update(learning_starts=50, batch_size=32, train_freq=4, buffer_size=1000,
                  target_update_interval=50)
    cls = algo_class(algo)
    model = cls("MlpPolicy", venv, **kw)
    model.learn(total_timesteps=200)
    model.save(out_dir / "model.zip")
    if vecnormalize:
        venv.save(str(out_dir / "vecnormalize.pkl"))
    (out_dir / "config.json").write_text(
        json.dumps({"algo": algo, "scenario": scenario.name, "run_id": f"test-{algo}"})
    )
    return out_dir


def _sb3_actions(run_dir: Path, algo: str, obs: np.ndarray) -> np.ndarray:
    model = algo_class(algo).load(str(run_dir / "model.zip"), device="cpu")
    vn_path = run_dir / "vecnormalize.pkl"
    if vn_path.exists():
        venv = DummyVecEnv([lambda: TinyEnv(SC_3D)])
        vn = VecNormalize.load(str(vn_path), venv)
        obs = vn.normalize_obs(obs)
    actions, _ = model.predict(obs, deterministic=True)
    return np.asarray(actions)


CASES = [
    ("sac", SC_3D, False),
    ("td3", SC_3D, False),
    ("ddpg", SC_3D, False),
    ("ppo", SC_3D, False),
    ("ppo", SC_3D, True),
    ("sac", SC_3D, True),
    ("dqn", SC_2D, False),
    ("ppo", SC_2D, False),
    ("d3qn", SC_2D, False),
    ("per", SC_2D, False),  # kfrl-train's name for PERDQN
]


@pytest.mark.parametrize(("algo", "scenario", "vecnorm"), CASES,
                         ids=[f"{a}-{s.dims}{'-vecnorm' if v else ''}" for a, s, v in CASES])
def test_round_trip_matches_sb3_predict(tmp_path, algo, scenario, vecnorm):
    run_dir = _train(algo, scenario, tmp_path / "run", vecnormalize=vecnorm)
    out = tmp_path / "policy.onnx"
    rc = export.main([str(run_dir), "-o", str(out)])
    assert rc == 0
    assert out.is_file()
    assert not out.with_name(out.name + ".data").exists()  # one self-contained file

    manifest = json.loads(manifest_path_for(out).read_text())
    assert manifest["size_bytes"] == out.stat().st_size
    assert manifest["parity"]["ok"] is True
    assert manifest["parity"]["random"]["n"] == 10_000  # the CLI default
    assert manifest["parity"]["env"]["n"] == 1000
    assert manifest["parity"]["env"]["ok"] is True

    policy = OnnxPolicy(out, expected_scenario=scenario)
    assert policy.metadata["kfrl.algo"] == algo
    assert policy.metadata["kfrl.run_id"] == f"test-{algo}"
    assert policy.metadata["kfrl.obs_normalization"] == ("vecnormalize" if vecnorm else "none")
    assert policy.metadata == manifest["metadata"]

    rng = np.random.default_rng(7)
    obs = rng.uniform(-1, 1, (200, scenario.obs_dim)).astype(np.float32)
    want = _sb3_actions(run_dir, algo, obs)
    got = np.array([policy.act(o) for o in obs])
    if scenario.actions == "discrete":
        assert got.dtype.kind == "i"
        np.testing.assert_array_equal(got, want)
    else:
        assert got.shape == (200, scenario.act_dim)
        np.testing.assert_allclose(got, want, atol=2e-5)
        # A trained net that always says the same thing would make this test vacuous.
        assert np.ptp(got, axis=0).max() > 1e-3


def test_bare_zip_and_dynamic_batch(tmp_path):
    run_dir = _train("td3", SC_3D, tmp_path / "run")
    (run_dir / "config.json").unlink()
    out = tmp_path / "dyn.onnx"
    assert export.main([str(run_dir / "model.zip"), "-o", str(out)]) == 2  # scenario unknown
    rc = export.main([str(run_dir / "model.zip"), "-o", str(out), "--scenario", SC_3D.name,
                      "--dynamic-batch", "--n-random-obs", "500"])
    assert rc == 0
    import onnxruntime as ort

    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    obs = np.random.default_rng(0).uniform(-1, 1, (7, 5)).astype(np.float32)
    (batch,) = sess.run(["action"], {"obs": obs})
    policy = OnnxPolicy(out)
    assert policy.metadata["kfrl.algo"] == "td3"  # inferred from the zip's policy class
    np.testing.assert_allclose(batch, np.array([policy.act(o) for o in obs]), atol=1e-6)


def test_parity_mismatch_exits_nonzero_and_leaves_no_file(tmp_path, monkeypatch, capsys):
    run_dir = _train("sac", SC_3D, tmp_path / "run")
    out = tmp_path / "policy.onnx"
    real = export._torch_outputs

    def skewed(module, obs):  # the reference disagrees with what was exported
        return [o + 1e-3 for o in real(module, obs)]

    monkeypatch.setattr(export, "_torch_outputs", skewed)
    rc = export.main([str(run_dir), "-o", str(out), "--n-random-obs", "100"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "parity check failed" in err and "max_abs_diff" in err
    assert not out.exists() and not manifest_path_for(out).exists()


def test_export_fails_when_the_environment_parity_check_cannot_run(tmp_path, capsys):
    run_dir = _train("sac", SC_3D, tmp_path / "run")
    cfg = json.loads((run_dir / "config.json").read_text())
    # An env option the world does not know: the run's env cannot be built, so the exported
    # graph was never checked on the observations it will fly on.
    (run_dir / "config.json").write_text(json.dumps({**cfg, "env_kwargs": {"no_such": 1}}))
    out = tmp_path / "policy.onnx"
    rc = export.main([str(run_dir), "-o", str(out), "--n-random-obs", "100"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "environment parity check cannot run" in err and "no_such" in err
    assert not out.exists() and not manifest_path_for(out).exists()


def test_algo_aliases_name_the_same_registry_entry(tmp_path):
    run_dir = _train("per", SC_2D, tmp_path / "run")
    out = tmp_path / "p.onnx"
    rc = export.main([str(run_dir / "model.zip"), "-o", str(out), "--scenario", SC_2D.name,
                      "--algo", "PERDQN", "--n-random-obs", "100", "--n-env-obs", "50"])
    assert rc == 0
    assert OnnxPolicy(out).metadata["kfrl.algo"] == "perdqn"


def test_wrong_scenario_for_checkpoint_is_refused(tmp_path, capsys):
    run_dir = _train("dqn", SC_2D, tmp_path / "run")
    rc = export.main([str(run_dir / "model.zip"), "-o", str(tmp_path / "p.onnx"),
                      "--scenario", SC_3D.name, "--algo", "dqn"])
    assert rc == 2
    assert "observation space shape" in capsys.readouterr().err


def test_missing_source_and_unknown_algo(tmp_path, capsys):
    assert export.main([str(tmp_path / "nope"), "-o", str(tmp_path / "p.onnx")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    run_dir = _train("ppo", SC_3D, tmp_path / "run")
    rc = export.main([str(run_dir), "-o", str(tmp_path / "p.onnx"), "--algo", "a2c"])
    assert rc == 2
    assert "algo" in capsys.readouterr().err


def test_checkpoint_inside_run_dir_needs_its_own_vecnormalize(tmp_path, capsys):
    run_dir = _train("ppo", SC_3D, tmp_path / "run", vecnormalize=True)
    cfg = json.loads((run_dir / "config.json").read_text())
    (run_dir / "config.json").write_text(json.dumps({**cfg, "normalize": True}))
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir()
    ckpt = ckpt_dir / "model_200_steps.zip"
    ckpt.write_bytes((run_dir / "model.zip").read_bytes())
    out = tmp_path / "c.onnx"
    # The run's final statistics are not the checkpoint's: refuse rather than guess.
    assert export.main([str(ckpt), "-o", str(out)]) == 2
    assert "normalize=true but no vecnormalize.pkl" in capsys.readouterr().err
    rc = export.main([str(ckpt), "-o", str(out), "--vecnormalize",
                      str(run_dir / "vecnormalize.pkl"), "--n-random-obs", "500"])
    assert rc == 0
    policy = OnnxPolicy(out)
    assert policy.metadata["kfrl.run_id"] == "test-ppo"  # found ../config.json
    assert policy.metadata["kfrl.obs_normalization"] == "vecnormalize"
    obs = np.random.default_rng(1).uniform(-1, 1, (50, 5)).astype(np.float32)
    np.testing.assert_allclose(np.array([policy.act(o) for o in obs]),
                               _sb3_actions(run_dir, "ppo", obs), atol=2e-5)


def test_tracker_kind_and_settings_follow_the_run() -> None:
    from onboard.contract import Scenario
    from onboard.estimation import TrackerConfig
    from training.export import tracker_settings

    sc = Scenario("3d", "dynamic", "random")
    cv = tracker_settings(sc, None)
    assert cv["kfrl.tracker_kind"] == "cv" and "kfrl.pendulum_ekf_config" not in cv
    assert TrackerConfig(**json.loads(cv["kfrl.tracker_config"])).dims == 3
    ekf = tracker_settings(sc, {"tracker_kind": "pendulum_ekf", "detection_noise_m": 0.1})
    assert ekf["kfrl.tracker_kind"] == "pendulum_ekf"
    assert json.loads(ekf["kfrl.tracker_config"])["meas_noise_m"] == 0.1
    assert "omega_init_rad_s" in json.loads(ekf["kfrl.pendulum_ekf_config"])
    # static gates have no swing to identify: the env runs CV there, and so must the daemon
    static = tracker_settings(Scenario("3d", "static", "random"), {"tracker_kind": "pendulum_ekf"})
    assert static["kfrl.tracker_kind"] == "cv"
