"""kfrl-eval: held-out metrics of a run directory (SB3) and of its exported ONNX (OnnxPolicy)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from onboard.contract import Scenario
from training.cli import eval_main
from training.evaluate import (
    OMEGA_SWEEP_RAD_S,
    EvalConfig,
    EvalError,
    check_disjoint,
    evaluate,
    load_target,
    run_episodes,
    summarise,
    wilson_interval,
)
from training.train import TrainConfig, train_one

SCENARIO = "3d-RSP_DG-continuous"
KW = {"gates": "dynamic", "start": "random", "observation": "truth", "dynamics": "px4",
      "randomise": True}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    cfg = TrainConfig(algo="ppo", scenario=SCENARIO, steps=128, n_envs=2, out=str(out),
                      net_arch=(16, 16), progress_bar=False, tensorboard=False)
    return train_one(cfg, seed=0).run_dir


def test_toward_the_gate_beats_flying_backwards():
    """The metrics follow behaviour: flying at the (true) gate succeeds, flying away never."""
    sc = Scenario.from_name(SCENARIO)
    toward = summarise(run_episodes(lambda o: o[:, :3], sc, KW, 30, 1_000_000), 2)
    away = summarise(run_episodes(lambda o: -o[:, :3], sc, KW, 30, 1_000_000), 2)
    assert toward["success_rate"] > 0.8
    assert away["success_rate"] == 0.0 and away["gate_pass_rates"] == [0.0, 0.0]
    assert toward["success_x_avg_reward"] == pytest.approx(
        toward["success_rate"] * toward["avg_reward_per_step"])
    rates = toward["gate_pass_rates"]
    assert rates[0] >= rates[1] == toward["success_rate"]


def test_same_seeds_same_episodes_and_chunking_does_not_matter(monkeypatch):
    sc = Scenario.from_name(SCENARIO)
    a = run_episodes(lambda o: o[:, :3], sc, KW, 12, 1_000_000)
    import training.evaluate as ev

    monkeypatch.setattr(ev, "CHUNK", 5)
    b = run_episodes(lambda o: o[:, :3], sc, KW, 12, 1_000_000)
    np.testing.assert_array_equal(a["steps"], b["steps"])
    np.testing.assert_allclose(a["score"], b["score"])


def test_eval_run_directory_writes_json_and_markdown(tiny_run, capsys):
    assert eval_main([str(tiny_run), "--episodes", "8", "--omega-sweep",
                      "--omega-episodes", "3"]) == 0
    res = json.loads((tiny_run / "eval.json").read_text())
    m = res["metrics"]
    assert res["kind"] == "sb3" and m["episodes"] == 8
    assert 0.0 <= m["success_rate"] <= 1.0 and m["mean_episode_steps"] >= 1
    assert [row["omega_rad_s"] for row in res["omega_sweep"]] == list(OMEGA_SWEEP_RAD_S)
    assert OMEGA_SWEEP_RAD_S[0] == 0.45 and OMEGA_SWEEP_RAD_S[-1] == 2.2
    assert {0.9, 1.8} <= set(OMEGA_SWEEP_RAD_S)
    md = (tiny_run / "eval.md").read_text()
    assert "success rate" in md and "| 2.20 |" in md
    assert "success rate" in capsys.readouterr().out


def test_exported_onnx_flies_like_the_checkpoint(tiny_run, tmp_path):
    from training import export

    onnx_path = tmp_path / "policy.onnx"
    assert export.main([str(tiny_run), "-o", str(onnx_path), "--n-random-obs", "200",
                        "--n-env-obs", "50"]) == 0
    sb3 = evaluate(load_target(EvalConfig(source=str(tiny_run))), 10, 2_000_000)
    onnx = evaluate(load_target(EvalConfig(source=str(onnx_path))), 10, 2_000_000)
    assert onnx["kind"] == "onnx"
    assert onnx["metrics"]["mean_episode_steps"] == sb3["metrics"]["mean_episode_steps"]
    assert onnx["metrics"]["success_rate"] == sb3["metrics"]["success_rate"]


def test_the_oracle_is_a_source_and_falls_off_at_fast_swings(tmp_path, capsys):
    out = tmp_path / "oracle.json"
    assert eval_main(["oracle", "--episodes", "20", "--omega-sweep", "--omega-grid", "0.6",
                      "2.2", "--omega-episodes", "60", "--json-out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["kind"] == "oracle" and res["scenario"] == SCENARIO
    assert res["env_kwargs"]["tracker_kind"] == "pendulum_ekf"
    slow, fast = res["omega_sweep"]
    assert (slow["omega_rad_s"], fast["omega_rad_s"]) == (0.6, 2.2)
    # It sees the true swing and flies at it: perfect when slow, losing the gate when fast.
    assert res["metrics"]["success_rate"] >= 0.95 and slow["success_rate"] >= 0.95
    assert fast["success_rate"] < 0.85 and fast["collisions"].get("fov", 0) > 0
    assert fast["failed_final_distance_m_median"] > 0.4
    assert "| 2.20 |" in capsys.readouterr().out
    with pytest.raises(EvalError, match="scenario"):
        load_target(EvalConfig(source="oracle", scenario="3d-XX-continuous"))


def test_held_out_evaluation_drops_the_training_omega_range(tiny_run, tmp_path):
    conf = json.loads((tiny_run / "config.json").read_text())
    wide = tmp_path / "wide"
    wide.mkdir()
    (wide / "model.zip").write_bytes((tiny_run / "model.zip").read_bytes())
    conf["env_kwargs"]["omega_range_rad_s"] = [0.45, 2.2]
    (wide / "config.json").write_text(json.dumps(conf))
    target = load_target(EvalConfig(source=str(wide)))
    assert "omega_range_rad_s" not in target.env_kwargs
    assert target.env_kwargs == load_target(EvalConfig(source=str(tiny_run))).env_kwargs


def test_held_out_seeds_must_not_overlap_training_seeds(tiny_run):
    with pytest.raises(EvalError, match="seed_base"):
        check_disjoint((0, 15), 10, 100)
    check_disjoint((0, 15), 16, 100)
    with pytest.raises(EvalError, match="seed_base"):
        evaluate(load_target(EvalConfig(source=str(tiny_run))), 5, 0)


def test_bad_sources_are_refused(tmp_path):
    with pytest.raises(EvalError, match="source"):
        load_target(EvalConfig(source=str(tmp_path / "missing")))
    with pytest.raises(EvalError, match="episodes"):
        EvalConfig(source="x", episodes=0)
    with pytest.raises(EvalError, match="omega_grid"):
        EvalConfig(source="x", omega_grid=(0.5, 11.0))
    assert eval_main([str(tmp_path)]) == 2


def test_wilson_interval_brackets_the_rate():
    lo, hi = wilson_interval(990, 1000)
    assert lo < 0.99 < hi and hi - lo < 0.02
    assert wilson_interval(0, 10)[0] == 0.0
