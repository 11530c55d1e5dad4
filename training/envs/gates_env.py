"""``GatesEnv``: the KFRL gate world as a Gymnasium env (the batched core with N = 1)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from training.envs.core import COLLISION_NAMES, EnvConfig, GatesCore
from training.envs.core_v2 import dims_of
from training.envs.options import make_config, make_core
from training.envs.render import render_world


def observation_space(cfg: EnvConfig) -> spaces.Box:
    d = dims_of(cfg)[0] if cfg.contract == "v2" else cfg.scenario.obs_dim
    return spaces.Box(-1.0, 1.0, shape=(d,), dtype=np.float32)


def action_space(cfg: EnvConfig) -> spaces.Space:
    if cfg.scenario.actions == "discrete":
        return spaces.Discrete(cfg.scenario.act_dim)
    if cfg.contract == "v2":
        return spaces.Box(-1.0, 1.0, shape=(dims_of(cfg)[1],), dtype=np.float32)
    return spaces.Box(-1.0, 1.0, shape=(cfg.scenario.n_dims,), dtype=np.float32)


def core_infos(core: GatesCore) -> list[dict[str, Any]]:
    """The info dicts of all copies (shared by the single and the vector env). Built from
    ``tolist()`` columns: at N = 1024 a per-copy numpy read would cost more than the step."""
    rel = core.rel_true_m[np.arange(core.n), core.target]
    dist = np.sqrt((rel * rel).sum(axis=1)).tolist()
    passed = core.gates_passed.tolist()
    miss = core.miss_m.tolist()
    return [
        {
            "success": s,
            "gate_index": t,
            "gates_passed": p,
            "distance_to_true_centre_m": d,
            "collision": COLLISION_NAMES[c],
            "miss_distance_m": m[:p],
        }
        for s, t, p, d, c, m in zip(
            core.success.tolist(), core.target.tolist(), passed, dist, core.collision.tolist(),
            miss, strict=True,
        )
    ]


class GatesEnv(gym.Env):
    """Fly a drone through the course's gates in order (the thesis' KFRL world).

    Registered as ``kfrl/Gates2D-v0`` and ``kfrl/Gates3D-v0`` (1000-step time limit).

    ## Observation space
    ``Box(-1, 1, (obs_dim,), float32)``, built by ``onboard.contract.observation_batch``:

    | scenario | obs | meaning |
    |---|---|---|
    | 2D static | (x, y) / 20 m | predicted target centre at t + tau minus drone |
    | 2D dynamic | (x, y) / 20 m, vy / 5 m/s | ... plus predicted gate minus drone velocity |
    | 3D static | (x, y, z) / 20 m | |
    | 3D dynamic | (x, y, z) / 20 m, (vy, vz) / 5 m/s | |

    The prediction comes from ``observation``: ``"kf"`` the batched Kalman tracker fed with
    simulated noisy detections; ``"truth"`` the true centre at t + tau (tau from the true
    distance) and the true gate velocity there; ``"raw"`` the latest raw detection and a
    finite-difference velocity. A gate never detected yet is at its nominal centre (course pivot
    minus the middle rod length), standing still.

    ## Action space
    | actions | space | meaning |
    |---|---|---|
    | continuous | ``Box(-1, 1, (dims,), float32)`` | direction of motion at v_max = 3 m/s |
    | discrete (2D) | ``Discrete(4)`` | up (+x), down (-x), right (+y), left (-y) |

    ## Rewards
    -30 on collision (world box, FOV, passing a gate off centre), +30 on reaching the last gate,
    otherwise the progress ``d_prev - d`` towards the predicted target centre.

    ## Info
    ``success``, ``gate_index`` (current target; stays on the last gate after success),
    ``gates_passed``, ``distance_to_true_centre_m`` (to the target's true centre), ``collision``
    (None, "world_box", "fov", "passed_off_centre"), ``miss_distance_m`` (per passed gate: the
    closest approach to its true centre during the step that reached it, so at most
    ``course.reach_radius_m``; the episode moves on to the next gate right there).

    ## Options
    ``dims``, ``gates``, ``start``, ``actions`` (the scenario); ``observation`` ("kf", "truth",
    "raw"); ``course`` (None, a path or a ``Course``; ``"random"``, ``"thesis"``, ``"slalom"``,
    ``"loop"`` or a course that needs v2 geometry fly contract v2, ``training.envs.core_v2``:
    13 gate-frame observations, a gate-frame direction, with ``contract``, ``course_seeds``,
    ``fov_grace_s`` and ``yaw_control``); ``dynamics`` ("px4" or "kinematic");
    ``randomise`` (per-episode vehicle randomisation); ``detection_noise_m``,
    ``detection_noise_per_m``, ``detection_dropout`` (default: the course's); ``omega_rad_s``
    (fix the swing speed); ``tracker`` (a ``TrackerConfig``); ``tracker_kind`` ("cv", the
    default, or "pendulum_ekf": the batched pendulum EKF with the course's pivots, used for 3D
    dynamic gates only -- static gates and 2D always run the CV tracker); ``render_mode``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}  # noqa: RUF012

    def __init__(self, render_mode: str | None = None, **options: Any) -> None:
        """``options``: the env keyword options (``training.envs.options.ENV_OPTIONS``, listed
        above) but ``max_episode_steps``, which is the registry's ``TimeLimit``."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode: must be None or 'rgb_array', got {render_mode!r}")
        if "max_episode_steps" in options:
            raise TypeError("max_episode_steps: the time limit is gym.make's (TimeLimit), not an "
                            "env option")
        self.config = make_config(**options)
        self.scenario = self.config.scenario
        self.render_mode = render_mode
        self.observation_space = observation_space(self.config)
        self.action_space = action_space(self.config)
        self.core: GatesCore = make_core(1, self.config)
        self._all = np.ones(1, dtype=bool)
        self._trajectory: list[np.ndarray] = []

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.core.rngs[0] = self.np_random
        obs = self.core.reset(self._all)
        if self.render_mode is not None:
            self._trajectory = [self.core.pos_m[0].copy()]
        return obs[0], core_infos(self.core)[0]

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action)
        r = self.core.step(a.reshape(1, -1) if a.ndim else a.reshape(1))
        if self.render_mode is not None:
            self._trajectory.append(self.core.pos_m[0].copy())
        # Truncation is the registry's TimeLimit wrapper's job (register(max_episode_steps=...)).
        return r.obs[0], float(r.reward[0]), bool(r.terminated[0]), False, core_infos(self.core)[0]

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        traj = np.array(self._trajectory) if self._trajectory else self.core.pos_m[:1].copy()
        return render_world(self.core, 0, traj)
