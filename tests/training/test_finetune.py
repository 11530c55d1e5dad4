"""``kfrl-train --init-from RUN``: the source's policy weights, the new run's own noise, a record
in config.json, and clear refusals for a source that does not fit."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch

from training.algos.registry import load_model
from training.cli import train_main
from training.train import TrainConfig, TrainError, build_run

SCENARIO = "3d-RSP_SG-continuous"
TINY = ["--scenario", SCENARIO, "--steps", "64", "--n-envs", "1", "--no-tensorboard",
        "--no-progress-bar"]


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("src")
    assert train_main(["--algo", "ppo", *TINY, "--net-arch", "8", "8", "--out", str(out),
                       "--run-id", "src", "--hparam", 'policy_kwargs={"log_std_init": 0.5}']) == 0
    return out / "src"


def test_the_run_starts_from_the_source_weights_with_its_own_noise(source, tmp_path) -> None:
    cfg = TrainConfig(algo="ppo", scenario=SCENARIO, n_envs=1, steps=64, net_arch=(8, 8),
                      out=str(tmp_path), run_id="ft", tensorboard=False, progress_bar=False,
                      init_from=str(source), hparam=('policy_kwargs={"log_std_init": -1.5}',))
    run = build_run(cfg, seed=3)
    try:
        want = load_model("ppo", str(source / "model.zip")).policy.state_dict()
        got = run.model.policy.state_dict()
        assert set(got) == set(want)
        for name in want:
            if name != "log_std":
                torch.testing.assert_close(got[name], want[name], rtol=0, atol=0, msg=name)
        torch.testing.assert_close(got["log_std"], torch.full_like(got["log_std"], -1.5))
        record = json.loads((tmp_path / "ft" / "config.json").read_text())["init_from"]
        assert record == {"path": str(source / "model.zip"), "run_id": "src",
                          "sha256": hashlib.sha256((source / "model.zip").read_bytes()).hexdigest(),
                          "kept_own": ["log_std"]}
    finally:
        run.venv.close()


def test_a_fine_tuned_run_trains_and_keeps_the_record(source, tmp_path) -> None:
    assert train_main(["--algo", "ppo", *TINY, "--net-arch", "8", "8", "--out", str(tmp_path),
                       "--run-id", "ft", "--init-from", str(source / "model.zip")]) == 0
    conf = json.loads((tmp_path / "ft" / "config.json").read_text())
    assert conf["init_from"]["run_id"] == "src" and (tmp_path / "ft" / "done").is_file()
    assert conf["train_args"]["init_from"] == str(source / "model.zip")


@pytest.mark.parametrize(("args", "says"), [
    (["--algo", "ppo", "--net-arch", "16", "16"], "policy differs"),
    (["--algo", "sac", "--net-arch", "8", "8"], "is a ppo run, this one is sac"),
])
def test_a_source_that_does_not_fit_is_refused(source, tmp_path, capsys, args, says) -> None:
    argv = [*args, *TINY, "--out", str(tmp_path), "--run-id", "ft", "--init-from", str(source)]
    assert train_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("kfrl-train: init_from:") and says in err
    assert not (tmp_path / "ft" / "done").exists()


def test_a_missing_source_and_a_second_start_are_refused(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:  # argparse's usage error, before any run directory
        train_main(["--algo", "ppo", *TINY, "--out", str(tmp_path),
                    "--init-from", str(tmp_path / "nowhere")])
    assert exc.value.code == 2 and not list(tmp_path.iterdir())
    assert "init_from: " + str(tmp_path / "nowhere") + " not found" in capsys.readouterr().err
    with pytest.raises(TrainError, match="give one start"):
        TrainConfig(algo="ppo", scenario=SCENARIO, init_from=str(tmp_path), dagger_steps=100)
    with pytest.raises(TrainError, match="init_from/normalize"):
        TrainConfig(algo="ppo", scenario=SCENARIO, init_from=str(tmp_path), normalize=True)


def test_a_normalised_source_is_refused(tmp_path, capsys) -> None:
    src = tmp_path / "src"
    assert train_main(["--algo", "ppo", *TINY, "--net-arch", "8", "8", "--out", str(tmp_path),
                       "--run-id", "src", "--normalize"]) == 0
    assert train_main(["--algo", "ppo", *TINY, "--net-arch", "8", "8", "--out", str(tmp_path),
                       "--run-id", "ft", "--init-from", str(src)]) == 2
    assert "was trained with --normalize" in capsys.readouterr().err
