"""kfrl-sweep: plan, local parallel processes, resume; Ray only where it is installed."""

from __future__ import annotations

import json

import pytest

from training.cli import sweep_main
from training.sweep import SweepConfig, SweepError, plan, run_sweep

TINY = "--net-arch 8 8 --no-tensorboard"


def tiny_cfg(out, **kw):
    base = dict(algos=("ppo",), scenarios=("3d-RSP_SG-continuous", "2d-FSP_SG-discrete"),
                seeds=(0,), steps=64, n_envs=1, out=str(out), workers=2, train_args=TINY)
    return SweepConfig(**(base | kw))


def test_plan_is_the_cross_product_minus_impossible_pairs(tmp_path):
    cfg = SweepConfig(algos=("sac", "dqn", "ppo"), seeds=(0, 1), out=str(tmp_path),
                      scenarios=("3d-RSP_DG-continuous", "2d-RSP_DG-discrete"))
    jobs, incompatible = plan(cfg)
    ids = {j.run_id for j in jobs}
    assert len(jobs) == 2 * 2 * 2  # sac x 3d, dqn x 2d, ppo x both; two seeds each
    assert "3d-RSP_DG-continuous_sac_kf_s1" in ids and "2d-RSP_DG-discrete_dqn_kf_s0" in ids
    assert sorted(incompatible) == ["dqn x 3d-RSP_DG-continuous", "sac x 2d-RSP_DG-discrete"]
    assert all(j.run_dir.parent == tmp_path for j in jobs)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"algos": ("bogus",)}, "algos"), ({"scenarios": ("nope",)}, "scenarios"),
    ({"workers": 0}, "workers"), ({"seeds": ()}, "seeds"), ({"steps": 0, "episodes": 0}, "steps"),
    ({"eval_episodes": -1}, "eval_episodes"),
])
def test_bad_sweep_config_names_the_field(kwargs, field):
    with pytest.raises(SweepError, match=field):
        SweepConfig(**kwargs)


@pytest.mark.integration
def test_local_sweep_runs_in_parallel_and_resumes(tmp_path):
    cfg = tiny_cfg(tmp_path)
    first = run_sweep(cfg)
    assert first["failed"] == [] and len(first["ran"]) == 2
    for run_id in first["ran"]:
        d = tmp_path / run_id
        assert (d / "done").is_file() and (d / "model.zip").is_file()
        assert json.loads((d / "config.json").read_text())["run_id"] == run_id
    second = run_sweep(cfg)
    assert second["ran"] == [] and sorted(second["skipped_done"]) == sorted(first["ran"])


@pytest.mark.integration
def test_sweep_evaluates_each_run_and_resumes_an_unevaluated_one(tmp_path):
    cfg = tiny_cfg(tmp_path, scenarios=("3d-RSP_SG-continuous",), eval_episodes=3)
    (run_id,) = run_sweep(cfg)["ran"]
    d = tmp_path / run_id
    metrics = json.loads((d / "eval.json").read_text())["metrics"]
    assert metrics["episodes"] == 3 and 0.0 <= metrics["success_rate"] <= 1.0
    trained_at = (d / "model.zip").stat().st_mtime_ns
    (d / "eval.json").unlink()  # interrupted after training, before the evaluation
    again = run_sweep(cfg)
    assert again["ran"] == [run_id] and (d / "eval.json").is_file()
    assert (d / "model.zip").stat().st_mtime_ns == trained_at  # not trained again
    assert run_sweep(cfg)["skipped_done"] == [run_id]


@pytest.mark.integration
def test_a_failing_job_is_reported(tmp_path):
    cfg = tiny_cfg(tmp_path, scenarios=("3d-RSP_SG-continuous",),
                   train_args="--hparam learning_rate=not_a_number " + TINY)
    res = run_sweep(cfg)
    assert len(res["failed"]) == 1 and res["ran"] == []
    assert (tmp_path / res["failed"][0] / "train.log").read_text()
    assert sweep_main(["--algos", "ppo", "--scenarios", "3d-RSP_SG-continuous", "--seeds", "0",
                       "--steps", "64", "--out", str(tmp_path),
                       "--train-args=--hparam learning_rate=not_a_number"]) == 1


def test_ray_missing_is_a_clear_error(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ray(name, *a, **kw):
        if name == "ray":
            raise ImportError("no ray here")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(SweepError, match="Ray is not installed"):
        run_sweep(tiny_cfg(tmp_path, ray_address="auto"))


@pytest.mark.integration
@pytest.mark.slow
def test_ray_sweep_same_layout(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, ignore_reinit_error=True)
    try:
        res = run_sweep(tiny_cfg(tmp_path, ray_address="auto"))
    finally:
        ray.shutdown()
    assert res["failed"] == [] and len(res["ran"]) == 2
    assert all((tmp_path / r / "done").is_file() for r in res["ran"])
