"""``kfrl-env-demo``: fly the scripted oracle through one scenario and save the rendered trajectory.

    kfrl-env-demo --scenario 3d-RSP_DG-continuous --seed 3 --out demo.png
    kfrl-env-demo --dims 2d --gates dynamic --start random --actions continuous
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import cv2

from onboard.contract import MAX_EPISODE_STEPS, Scenario
from training.envs.gates_env import GatesEnv
from training.envs.oracle import oracle_action

logger = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kfrl-env-demo", description=__doc__.splitlines()[0])
    p.add_argument("--scenario", help="a scenario name, e.g. 3d-RSP_DG-continuous (overrides "
                   "--dims/--gates/--start/--actions)")
    p.add_argument("--dims", choices=("2d", "3d"), default="3d")
    p.add_argument("--gates", choices=("static", "dynamic"), default="dynamic")
    p.add_argument("--start", choices=("fixed", "random"), default="random")
    p.add_argument("--actions", choices=("discrete", "continuous"), default=None,
                   help="default: discrete in 2D, continuous in 3D")
    p.add_argument("--observation", choices=("kf", "truth", "raw"), default="kf")
    p.add_argument("--dynamics", choices=("kinematic", "px4"), default="px4")
    p.add_argument("--course", type=Path, default=None, help="course TOML (default: bundled)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path("kfrl_env_demo.png"))
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.scenario:
        s = Scenario.from_name(args.scenario)
        dims, gates, start, actions = s.dims, s.gates, s.start, s.actions
    else:
        dims, gates, start, actions = args.dims, args.gates, args.start, args.actions
    env = GatesEnv(
        dims=dims, gates=gates, start=start, actions=actions, observation=args.observation,
        dynamics=args.dynamics, course=args.course, render_mode="rgb_array",
    )
    env.reset(seed=args.seed)
    info: dict = {}
    steps = 0
    total = 0.0
    for steps in range(1, MAX_EPISODE_STEPS + 1):  # noqa: B007  (steps is reported below)
        _, reward, terminated, _, info = env.step(oracle_action(env))
        total += reward
        if terminated:
            break
    img = env.render()
    assert img is not None
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
        logger.error("could not write %s", args.out)
        return 1
    print(
        f"scenario={env.scenario.name} seed={args.seed} success={info.get('success')} "
        f"steps={steps} return={total:.2f} collision={info.get('collision')} "
        f"miss_m={[round(m, 3) for m in info.get('miss_distance_m', [])]} out={args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
