"""``GatesVecEnv``: N copies of the gate world stepped at once, as an SB3 ``VecEnv``.

The same numpy core as ``GatesEnv`` with N copies; auto-reset with SB3's semantics
(``terminal_observation`` and ``TimeLimit.truncated`` in the infos, the new episode's first
observation returned). The time limit lives here because a VecEnv does not pass through the
Gymnasium registry. Copy ``i`` seeded with ``s`` (``seed(s0)`` gives ``s0 + i``) produces exactly
the trajectory of a ``GatesEnv`` reset with ``seed=s`` and auto-reset like ``DummyVecEnv`` does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvStepReturn

from onboard.contract import MAX_EPISODE_STEPS
from training.envs.options import make_config, make_core
from training.envs.gates_env import action_space, core_infos, observation_space


class GatesVecEnv(VecEnv):
    """``num_envs`` copies of ``GatesEnv`` (same keyword options, no rendering)."""

    def __init__(
        self, num_envs: int, max_episode_steps: int = MAX_EPISODE_STEPS, **env_options: Any
    ) -> None:
        """``env_options``: the env keyword options (``training.envs.options.ENV_OPTIONS``, the
        same as ``GatesEnv``'s), resolved by the same ``make_config``, so one option list serves
        both; an unknown option is a ``TypeError``."""
        self.config = make_config(**env_options, max_episode_steps=max_episode_steps)
        self.scenario = self.config.scenario
        self.render_mode = None
        self.core = make_core(num_envs, self.config)
        self._all = np.ones(num_envs, dtype=bool)
        self._actions: np.ndarray | None = None
        super().__init__(num_envs, observation_space(self.config), action_space(self.config))

    def reset(self) -> np.ndarray:
        for i, s in enumerate(self._seeds):
            if s is not None:
                self.core.rngs[i] = seeding.np_random(s)[0]
        obs = self.core.reset(self._all)
        self.reset_infos = core_infos(self.core)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        if self._actions is None:
            raise RuntimeError("step_wait: call step_async(actions) first")
        r = self.core.step(self._actions)
        self._actions = None
        done = r.terminated | r.truncated
        time_limit = r.truncated & ~r.terminated
        core = self.core
        infos = core_infos(core)
        for info, tl in zip(infos, time_limit.tolist(), strict=True):
            info["TimeLimit.truncated"] = tl
        obs = r.obs
        if np.any(done):
            rows = np.flatnonzero(done)
            for i in rows:
                infos[i]["terminal_observation"] = obs[i]
            new = core.reset(done)
            obs = np.where(done[:, None], new, obs)
            fresh = core_infos(core)
            for i in rows:
                self.reset_infos[i] = fresh[i]
        return obs, r.reward.astype(np.float32), done, infos

    def close(self) -> None:
        return None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        fn = getattr(self, method_name)
        return [fn(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]
