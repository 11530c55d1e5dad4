"""kfrl-report: Tables 5.1/5.2 from episodes.csv, beside the thesis, and the plots."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from training.cli import report_main
from training.report import (
    ReportConfig,
    ReportError,
    make_report,
    moving_average,
    run_metrics,
    table_rows,
)
from training.thesis_results import BY_RUN, THESIS_ROWS, thesis_row
from training.train import TrainConfig, train_one


def fake_run(tmp_path, name, scenario, algo, goal, steps, score):
    d = tmp_path / name
    d.mkdir()
    (d / "config.json").write_text(json.dumps({"scenario": scenario, "algo": algo,
                                               "run_id": name, "seed": 0}))
    with (d / "episodes.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode", "score", "goal_reached", "steps", "elapsed_s",
                    "avg_reward_per_step", "seed"])
        for i, (g, s, sc) in enumerate(zip(goal, steps, score, strict=True)):
            w.writerow([i + 1, sc, g, s, 0.01 * s, sc / s, 0])
    return d


def test_metrics_follow_the_thesis_definitions():
    goal = np.array([1, 0, 1, 1], dtype=float)
    steps = np.array([100, 40, 120, 110], dtype=float)
    score = np.array([45.0, -28.0, 44.0, 46.0])
    ep = {"score": score, "goal_reached": goal, "steps": steps, "elapsed_s": steps * 0.01,
          "avg_reward_per_step": score / steps}
    m = run_metrics(ep, first=3)  # only the first three episodes count
    assert m["total_episodes"] == 3 and m["goal_reached"] == 2
    assert m["success_rate"] == pytest.approx(2 / 3)
    assert m["avg_reward_per_step"] == pytest.approx(np.mean(score[:3] / steps[:3]))
    assert m["success_x_avg_reward"] == pytest.approx(m["success_rate"] * m["avg_reward_per_step"])
    assert m["avg_elapsed_s"] == pytest.approx(np.mean(steps[:3] * 0.01))


def test_thesis_numbers_are_the_spec_table():
    assert len(THESIS_ROWS) == 12
    assert thesis_row("RSP_DG", "sac").goal_reached == 759
    assert thesis_row("FSP_SG", "ppo").total_episodes == 984
    assert thesis_row("RSP_DG", "td3") is None
    for r in THESIS_ROWS:  # success = goal / episodes, up to the thesis' rounding
        assert abs(r.goal_reached / r.total_episodes - r.success_rate) < 0.01, r.run
    assert {r.table for r in THESIS_ROWS} == {"5.1", "5.2"}
    assert BY_RUN["FSP_DG_DDPG"].table == "5.1"


def test_seeds_are_averaged_with_their_spread(tmp_path):
    a = fake_run(tmp_path, "a", "3d-RSP_DG-continuous", "sac", [1, 1, 0, 1], [10] * 4, [5.0] * 4)
    b = fake_run(tmp_path, "b", "3d-RSP_DG-continuous", "sac", [0, 1, 0, 0], [10] * 4, [1.0] * 4)
    c = fake_run(tmp_path, "c", "2d-FSP_SG-discrete", "dqn", [1, 1], [10, 10], [2.0, 2.0])
    from training.report import find_runs

    rows = {r["run"]: r for r in table_rows(find_runs((str(tmp_path),)), first=1000)}
    sac = rows["RSP_DG_SAC"]
    assert sac["seeds"] == 2 and sac["table"] == "5.2"
    assert sac["success_rate"] == pytest.approx((0.75 + 0.25) / 2)
    assert sac["success_rate_std"] == pytest.approx(0.25)
    assert sac["thesis_goal_reached"] == 759
    dqn = rows["FSP_SG_DQN"]
    assert dqn["table"] == "5.1" and dqn["thesis_success_rate"] is None
    assert a.exists() and b.exists() and c.exists()


def test_held_out_success_and_wall_times_sit_beside_the_training_columns(tmp_path):
    from training.report import find_runs, tables_markdown

    for name, success, wall in (("a", 1.0, 100.0), ("b", 0.98, 120.0)):
        d = fake_run(tmp_path, name, "3d-RSP_DG-continuous", "sac", [1, 1], [10] * 2, [5.0] * 2)
        conf = json.loads((d / "config.json").read_text())
        conf["result"] = {"wall_time_s": wall, "dagger_wall_time_s": 40.0}
        (d / "config.json").write_text(json.dumps(conf))
        (d / "eval.json").write_text(json.dumps({"metrics": {"success_rate": success,
                                                             "episodes": 1000}}))
    fake_run(tmp_path, "c", "3d-RSP_DG-continuous", "ppo", [1], [10], [5.0])  # never evaluated
    rows = {r["run"]: r for r in table_rows(find_runs((str(tmp_path),)), first=1000)}
    sac, ppo = rows["RSP_DG_SAC"], rows["RSP_DG_PPO"]
    assert sac["heldout_success"] == pytest.approx(0.99)
    assert sac["heldout_success_std"] == pytest.approx(0.01)
    assert sac["heldout_episodes"] == 1000
    assert sac["rl_wall_s"] == pytest.approx(110.0) and sac["warm_start_s"] == pytest.approx(40.0)
    assert np.isnan(ppo["heldout_success"]) and np.isnan(ppo["rl_wall_s"])
    md = tables_markdown(list(rows.values()), 1000)
    assert "0.990 ± 0.010 (1000)" in md and "held-out success" in md
    bad = tmp_path / "a" / "eval.json"
    bad.write_text(json.dumps({"metrics": {"episodes": 1000}}))
    with pytest.raises(ReportError, match="not a kfrl-eval result"):
        table_rows(find_runs((str(tmp_path),)), first=1000)


def test_moving_average_is_a_trailing_mean():
    x = np.array([1.0, 0.0, 1.0, 1.0])
    np.testing.assert_allclose(moving_average(x, 2), [1.0, 0.5, 0.5, 1.0])


def test_report_on_a_tiny_run_writes_tables_and_plots(tmp_path, capsys):
    runs = tmp_path / "runs"
    cfg = TrainConfig(algo="ppo", scenario="3d-RSP_DG-continuous", episodes=4, n_envs=2,
                      dynamics="kinematic", out=str(runs), net_arch=(16, 16),
                      progress_bar=False, tensorboard=False)
    run_dir = train_one(cfg, seed=0).run_dir
    (run_dir / "eval.json").write_text(json.dumps({"kind": "sb3", "omega_sweep": [
        {"omega_rad_s": 0.45, "success_rate": 0.5}, {"omega_rad_s": 0.6, "success_rate": 0.25}]}))
    out = tmp_path / "report"
    assert report_main([str(runs), "--out", str(out), "--trajectories", "1"]) == 0
    md = (out / "tables.md").read_text()
    assert "Table 5.2" in md and "RSP_DG_PPO" in md and "726" in md  # the thesis' goal count
    assert "Table 5.1" not in md  # no fixed-start run given
    with (out / "tables.csv").open() as f:
        (row,) = list(csv.DictReader(f))
    assert float(row["total_episodes"]) == 4
    for name in ("learning_curves.png", "speed_sweep.png",
                 f"trajectories_{run_dir.name}.png"):
        assert (out / name).stat().st_size > 1000, name
    assert "wrote:" in capsys.readouterr().out


def test_no_runs_is_an_error(tmp_path):
    with pytest.raises(ReportError, match="run_dirs"):
        ReportConfig()
    assert report_main([str(tmp_path)]) == 2


def test_beside_puts_another_campaigns_success_next_to_each_row(tmp_path):
    """--beside: the warm-start campaign's training and held-out success beside the from-scratch
    rows, matched on scenario and algorithm; "-" for a row it does not have."""
    runs = tmp_path / "runs"
    runs.mkdir()
    fake_run(runs, "sac", "3d-RSP_DG-continuous", "sac", [0, 1, 0, 0], [10] * 4, [1.0] * 4)
    fake_run(runs, "td3", "3d-RSP_DG-continuous", "td3", [0, 0], [10] * 2, [1.0] * 2)
    beside = tmp_path / "warm.csv"
    with beside.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "algo", "success_rate", "success_rate_std", "heldout_success",
                    "heldout_success_std"])
        w.writerow(["3d-RSP_DG-continuous", "sac", "0.988", "0.004", "0.997", "0.001"])
        w.writerow(["3d-RSP_SG-continuous", "sac", "0.5", "", "0.25", ""])
    out = tmp_path / "report"
    assert report_main([str(runs), "--out", str(out), "--trajectories", "0", "--beside",
                        str(beside), "--beside-label", "warm start"]) == 0
    md = (out / "tables.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| run"))
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols.index("warm start: success") == cols.index("RL env steps") + 1
    assert cols.index("warm start: held-out") + 1 == cols.index("thesis: goal")
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.strip("|").split("|")]
            for line in md.splitlines() if line.startswith("| RSP_DG_")}
    assert len(rows["RSP_DG_SAC"]) == len(cols)
    sac = dict(zip(cols, rows["RSP_DG_SAC"], strict=True))
    assert sac["success"] == "0.250"  # this campaign's own first 1000 episodes
    assert sac["warm start: success"] == "0.988 ± 0.004"
    assert sac["warm start: held-out"] == "0.997 ± 0.001"
    td3 = dict(zip(cols, rows["RSP_DG_TD3"], strict=True))
    assert td3["warm start: success"] == td3["warm start: held-out"] == "-"
    with (out / "tables.csv").open() as f:
        by_algo = {r["algo"]: r for r in csv.DictReader(f)}
    assert float(by_algo["sac"]["beside_heldout_success"]) == pytest.approx(0.997)
    assert by_algo["td3"]["beside_success_rate"] == ""


def test_beside_without_its_columns_is_an_error(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    fake_run(runs, "sac", "3d-RSP_DG-continuous", "sac", [1], [10], [1.0])
    bad = tmp_path / "bad.csv"
    bad.write_text("scenario,algo,success_rate\n3d-RSP_DG-continuous,sac,0.5\n")
    with pytest.raises(ReportError, match=r"beside: .* needs the columns"):
        make_report(ReportConfig(run_dirs=(str(runs),), out=str(tmp_path / "r"), trajectories=0,
                                 beside=str(bad)))
    assert report_main([str(runs), "--out", str(tmp_path / "r"), "--beside",
                        str(tmp_path / "missing.csv")]) == 2
