"""VecPPO: PPO over hundreds of ``GatesVecEnv`` copies with a lean, CleanRL-style training loop.

``VecPPO`` *is* an SB3 ``PPO`` (same constructor, same ``ActorCriticPolicy``, same checkpoint):
only ``learn`` is replaced. So ``model.save`` writes an ordinary PPO ``model.zip`` that
``PPO.load``, ``kfrl-eval`` and ``kfrl-export`` read unchanged, and SB3's callbacks (episode
logger, checkpoints, progress bar) and TensorBoard logger run as they do for SB3's PPO.

Why a new loop: SB3's ``collect_rollouts`` and ``train`` pay per-step Python overhead (buffer
dicts, numpy <-> torch per call, 64-sample minibatches) that dominates at 20 Hz control and a
64x64 network. Here one rollout is ``n_steps`` batched steps of all copies into preallocated
tensors, GAE is vectorised over copies, and the update uses few large minibatches.

Training-side choices (the task itself is unchanged; see docs/training.md, "Why from-scratch RL
learned nothing"):

* ``reward_scale`` multiplies the rewards the learner sees (not the logged scores): with the
  +-30 terminals next to ~0.15 m/step progress, unscaled returns make the value loss dominate
  the shared gradient.
* Time-limit truncations bootstrap with the value of ``terminal_observation`` (a truncated
  episode did not end), as SB3 does.
* ``DirectionFeatures`` (default, via ``policy_kwargs``) feeds the network the observation's
  position part as a unit vector and a log distance beside the raw observation. It is a fixed
  function of the contract observation inside the network, so the exported actor still sees
  only the contract observation.
* ``DirectionPolicy`` (what ``"MlpPolicy"`` means here) projects the Gaussian mean onto the
  unit sphere: the contract commands only the action's direction.
* ``progress_weight``: potential-based shaping, the env's own progress reward weighted up on
  non-terminal steps (the +-30 steps unchanged).
* ``reach_curriculum`` (off by default): a larger reach radius for the *training* envs early on.
  It sets ``GatesCore._reach_m`` of the training env directly; held-out envs are built fresh.
* ``omega_curriculum`` (off by default): ``[start rad/s, fraction]``, the training envs' upper
  end of the gate-swing ω range rises linearly from the start value to the env's own (its
  ``omega_range_rad_s``) over that fraction of the budget (``envs.curriculum.set_omega_high``).
* ``view_weight`` (off by default): potential-based shaping towards keeping the target well
  inside the camera's view, phi = -view_weight x ratio^2 with ``envs.curriculum.view_ratio`` (the
  target's true off-axis ratio, 1 at the FOV's edge). Privileged state, reward only: the actor
  still sees the contract observation.
* ``std_anneal`` (off by default): ``[final std, start fraction]``, from that fraction of the
  budget on, the Gaussian's std is capped by a ceiling falling log-linearly from 1 to the final
  std at the end. The exported actor is the mean: a policy trained at std ~0.5 leans on the
  noise (a jittered direction command is a slower mean velocity through the vehicle's lag), and
  its mean alone flies worse (docs/training.md, "Fast swings").
"""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.utils import LinearSchedule
from torch import nn

from training.envs import curriculum


class DirectionFeatures(BaseFeaturesExtractor):
    """[obs, p / |p|, log(|p| * POS_SCALE_M)] with p the observation's position part (the first
    ``n_pos`` components). Near a gate the raw position is ~0.01 of the clipping scale, where an
    MLP's output barely changes; the unit vector keeps the aiming signal at full scale."""

    def __init__(self, observation_space: spaces.Box, n_pos: int = 3) -> None:
        n_obs = int(observation_space.shape[0])
        super().__init__(observation_space, features_dim=n_obs + n_pos + 1)
        self.n_pos = n_pos

    def forward(self, obs: th.Tensor) -> th.Tensor:
        from onboard.contract import POS_SCALE_M

        p = obs[:, : self.n_pos]
        dist = th.sqrt((p * p).sum(dim=1, keepdim=True) + 1e-8)
        return th.cat([obs, p / dist, th.log(dist * POS_SCALE_M + 1e-3)], dim=1)


#: The fast trainer's defaults (SB3 PPO keyword names, plus ``reward_scale``). Chosen by the
#: runs in docs/training.md; ``--hparam`` overrides win.
DEFAULT_HPARAMS: dict[str, Any] = {
    "n_steps": 16,  # 8 (at 512 copies) learned nothing in 1.5 M steps
    "batch_size": 2048,
    "n_epochs": 4,  # with the batch: a third of the update's cost of 10 epochs of 512
    "learning_rate": 6e-4,  # 1e-3 at 512-sample batches unlearned RSP_DG seed 0 after 1 M steps
    # ... and a constant 6e-4 drifted: RSP_DG 1.5 M steps 0.961 / 0.980 / 0.990 held-out (seeds
    # 0-2); linear to zero over 3 M (the registry's budget): 0.994 / 1.000 / 0.986
    "anneal_lr": True,
    "gamma": 0.99,
    "gae_lambda": 0.95,
    "clip_range": 0.2,
    "ent_coef": 0.0,
    "vf_coef": 0.5,
    "max_grad_norm": 0.5,
    "reward_scale": 0.1,
    "progress_weight": 3.0,
    "policy_kwargs": {"net_arch": [64, 64], "log_std_init": 0.0,
                      "features_extractor_class": DirectionFeatures},
}
#: Copies the fast trainer is meant for (``--n-envs``); fewer work, just slower (a step's numpy
#: and torch calls cost per call, not per copy, up to a few hundred copies).
DEFAULT_N_ENVS = 512


class UnitDirection(nn.Module):
    """Projects the actor's mean onto the unit sphere (continuous actions)."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        return x / th.sqrt((x * x).sum(dim=-1, keepdim=True) + 1e-6)


class DirectionPolicy(ActorCriticPolicy):
    """``ActorCriticPolicy`` whose Gaussian mean is a unit vector. The contract commands only the
    action's *direction*, so a mean of norm 0.1 (a fresh network) under noise of std 0.4 flies a
    nearly random direction; on the unit sphere the same std is a +-20 deg cone. The projection
    sits inside ``action_net``, so the exported actor emits the same unit vector."""

    def __init__(self, *args: Any, action_init_gain: float = 1.0, **kwargs: Any) -> None:
        self.action_init_gain = float(action_init_gain)  # read by _build, inside super().__init__
        super().__init__(*args, **kwargs)

    def _build(self, lr_schedule: Any) -> None:
        super()._build(lr_schedule)
        if isinstance(self.action_space, spaces.Box):
            # SB3 initialises action_net with gain 0.01 (a mean near 0); through the projection
            # that means gradients ~1/|mean| = 100 at first and a direction that rotates ever
            # slower as |mean| grows. Gain 1 starts the pre-projection mean near unit norm.
            if self.ortho_init and isinstance(self.action_net, nn.Linear):
                nn.init.orthogonal_(self.action_net.weight, gain=self.action_init_gain)
            self.action_net = nn.Sequential(self.action_net, UnitDirection())
            self.optimizer = self.optimizer_class(
                self.parameters(), lr=lr_schedule(1), **_fast_optimizer_kwargs(
                    self.optimizer_class, self.optimizer_kwargs)
            )


def _fast_optimizer_kwargs(cls: type, kwargs: dict[str, Any]) -> dict[str, Any]:
    """Adam's fused CPU kernel unless asked otherwise: the per-parameter loop of the default
    implementation is a fifth of a 512-sample minibatch step at 64x64 (docs/training.md,
    "Throughput"). The same update to round-off."""
    if cls is th.optim.Adam and "fused" not in kwargs and "foreach" not in kwargs:
        return {**kwargs, "fused": True}
    return kwargs


class VecPPO(PPO):
    """SB3 PPO with a batched rollout/update loop (``learn``); everything else is PPO's.
    ``"MlpPolicy"`` means ``DirectionPolicy`` here."""

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": DirectionPolicy}

    def __init__(self, *args: Any, reward_scale: float = 1.0, progress_weight: float = 0.0,
                 reach_curriculum: tuple[float, float] | list[float] | None = None,
                 anneal_lr: bool = False,
                 omega_curriculum: tuple[float, float] | list[float] | None = None,
                 view_weight: float = 0.0,
                 std_anneal: tuple[float, float] | list[float] | None = None,
                 **kwargs: Any) -> None:
        if not (np.isfinite(reward_scale) and reward_scale > 0.0):
            raise ValueError(f"reward_scale: must be a finite number > 0, got {reward_scale}")
        if not (np.isfinite(progress_weight) and progress_weight >= 0.0):
            raise ValueError(f"progress_weight: must be a finite number >= 0, got "
                             f"{progress_weight}")
        self.reward_scale = float(reward_scale)
        self.progress_weight = float(progress_weight)
        if reach_curriculum is not None:
            r0, frac = (float(x) for x in reach_curriculum)
            if not (r0 > 0.0 and 0.0 < frac <= 1.0):
                raise ValueError(f"reach_curriculum: (start radius m > 0, fraction in (0, 1]), "
                                 f"got {reach_curriculum}")
            reach_curriculum = (r0, frac)
        self.reach_curriculum = reach_curriculum
        if omega_curriculum is not None:
            w0, frac = (float(x) for x in omega_curriculum)
            if not (math.isfinite(w0) and w0 >= 0.0 and 0.0 < frac <= 1.0):
                raise ValueError(f"omega_curriculum: (start rad/s >= 0, fraction in (0, 1]), "
                                 f"got {omega_curriculum}")
            omega_curriculum = (w0, frac)
        self.omega_curriculum = omega_curriculum
        if not (np.isfinite(view_weight) and view_weight >= 0.0):
            raise ValueError(f"view_weight: must be a finite number >= 0, got {view_weight}")
        self.view_weight = float(view_weight)
        self._view_phi: np.ndarray | None = None  # phi of each copy's current state
        if std_anneal is not None:
            s1, frac = (float(x) for x in std_anneal)
            if not (math.isfinite(s1) and 0.0 < s1 <= 1.0 and 0.0 <= frac < 1.0):
                raise ValueError(f"std_anneal: (final std in (0, 1], start fraction in [0, 1)), "
                                 f"got {std_anneal}")
            std_anneal = (s1, frac)
        self.std_anneal = std_anneal
        self.anneal_lr = bool(anneal_lr)
        lr = kwargs.get("learning_rate", 3e-4)
        if self.anneal_lr and not callable(lr):
            # Linear to zero over the budget (CleanRL's default): a constant rate keeps moving
            # a policy that has already learnt, and RSP_DG seeds drifted off after 1 M steps.
            kwargs["learning_rate"] = LinearSchedule(float(lr), 0.0, 1.0)
        super().__init__(*args, **kwargs)

    def learn(  # type: ignore[override]
        self,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 1,
        tb_log_name: str = "VecPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> VecPPO:
        total, cb = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        cb.on_training_start(locals(), globals())
        buf = _Buffers(self.n_steps, self.env.num_envs, self.observation_space, self.action_space)
        self._check_core_hooks()
        self._set_omega_high()
        self._view_phi = self._view_potential()
        t0, iteration = time.perf_counter(), 0
        while self.num_timesteps < total:
            if not self._rollout(buf, cb):
                break
            iteration += 1
            self._update_current_progress_remaining(self.num_timesteps, total)
            self._set_reach_radius()
            self._set_omega_high()
            stats = self._update(buf)
            self._cap_std()
            if log_interval and iteration % log_interval == 0:
                self._log(stats, t0)
        cb.on_training_end()
        return self

    # ------------------------------------------------------------------------------------------

    def _rollout(self, buf: _Buffers, cb: Any) -> bool:
        """``n_steps`` steps of every copy into ``buf``; False when a callback stops training."""
        env, policy = self.env, self.policy
        policy.set_training_mode(False)
        obs = self._last_obs
        n_envs = env.num_envs
        for t in range(self.n_steps):
            if self.use_sde and (t == 0 or (self.sde_sample_freq > 0
                                            and t % self.sde_sample_freq == 0)):
                policy.reset_noise(n_envs)  # gSDE: a new exploration matrix (SB3's rule)
            obs_t = th.as_tensor(obs, dtype=th.float32)
            with th.no_grad():
                actions, values, logp = self._sample(obs_t)
            new_obs, rewards, dones, infos = env.step(actions.numpy())
            self.num_timesteps += n_envs
            cb.update_locals({"rewards": rewards, "dones": dones, "infos": infos,
                              "n_envs": n_envs})
            if not cb.on_step():
                return False
            r = th.as_tensor(rewards, dtype=th.float32) * self.reward_scale
            r += self._progress_bonus(rewards, dones, infos)
            r += self._bootstrap_truncated(dones, infos)
            r += self._view_bonus(dones)
            buf.store(t, obs_t, actions, r, self._last_episode_starts, values.flatten(), logp)
            obs = new_obs
            self._last_episode_starts = dones
        self._last_obs = obs
        with th.no_grad():
            last_v = policy.predict_values(th.as_tensor(obs, dtype=th.float32)).flatten()
        buf.finish(last_v, th.as_tensor(dones, dtype=th.float32), self.gamma, self.gae_lambda)
        return True

    def _lean(self) -> bool:
        """Whether the Gaussian's log-prob is computed here (a diagonal Gaussian over a Box with a
        shared extractor) instead of through SB3's distribution objects."""
        return (not self.use_sde and isinstance(self.action_space, spaces.Box)
                and self.policy.share_features_extractor)

    def _sample(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """(actions, values, log-probs) of one rollout step: ``policy(obs)`` for a diagonal
        Gaussian without SB3's distribution objects (most of an inference's time at 128
        copies); anything else goes through SB3."""
        p = self.policy
        if not self._lean():
            return p(obs)
        latent_pi, latent_vf = p.mlp_extractor(p.extract_features(obs))
        mean = p.action_net(latent_pi)
        log_std = p.log_std.expand_as(mean)
        z = th.randn_like(mean)
        actions = mean + z * th.exp(log_std)
        logp = (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=1)
        return actions, p.value_net(latent_vf), logp

    def _set_reach_radius(self) -> None:
        """Curriculum over the reach radius: from ``reach_curriculum[0]`` down to the course's
        radius, linearly over the first ``reach_curriculum[1]`` of the budget, then the course's
        for good. Training episodes only (held-out evaluation builds its own envs)."""
        core = getattr(self.env, "core", None)
        if self.reach_curriculum is None or core is None:
            return
        final_m = core.cfg.course.reach_radius_m
        r0, frac = self.reach_curriculum
        done = min(1.0, (1.0 - self._current_progress_remaining) / frac)
        core._reach_m = max(final_m, r0 + (final_m - r0) * done)

    def _check_core_hooks(self) -> None:
        """The ω curriculum and the view shaping act on the training env's ``GatesCore``."""
        wants = self.omega_curriculum is not None or self.view_weight > 0.0
        if wants and getattr(self.env, "core", None) is None:
            raise ValueError("omega_curriculum / view_weight: need a GatesVecEnv (its GatesCore) "
                             "as the training env")

    def _set_omega_high(self) -> None:
        """Curriculum over the gate swing: the training envs' highest ω from
        ``omega_curriculum[0]`` up to the env's own over the first ``omega_curriculum[1]`` of the
        budget, then the env's range for good. New episodes only; held-out envs are built
        fresh."""
        if self.omega_curriculum is None:
            return
        core = self.env.core  # type: ignore[attr-defined]
        final = max(g.omega_rad_s[1] for g in core.cfg.course.gates)
        w0, frac = self.omega_curriculum
        done = min(1.0, (1.0 - self._current_progress_remaining) / frac)
        curriculum.set_omega_high(core, min(final, w0 + (final - w0) * done))

    def _cap_std(self) -> None:
        """``std_anneal``: clamp log_std to the ceiling log(std) of this point of the budget."""
        if self.std_anneal is None or not hasattr(self.policy, "log_std"):
            return
        s1, frac = self.std_anneal
        done = 1.0 - self._current_progress_remaining
        if done <= frac:
            return
        ceiling = math.log(s1) * min(1.0, (done - frac) / (1.0 - frac))
        with th.no_grad():
            self.policy.log_std.clamp_(max=ceiling)

    def _view_potential(self) -> np.ndarray | None:
        if self.view_weight <= 0.0:
            return None
        return -self.view_weight * curriculum.view_ratio(self.env.core) ** 2  # type: ignore[attr-defined]

    def _view_bonus(self, dones: np.ndarray) -> th.Tensor | float:
        """gamma phi(s') - phi(s) of the view potential (scaled reward units); phi(s') = 0 where
        an episode ended. The core has already reset those copies, so its phi there is the new
        episode's first state: the next step's phi(s)."""
        if self._view_phi is None:
            return 0.0
        phi_now = self._view_potential()
        assert phi_now is not None
        f = self.gamma * np.where(dones, 0.0, phi_now) - self._view_phi
        self._view_phi = phi_now
        return th.as_tensor(f, dtype=th.float32) * self.reward_scale

    def _progress_bonus(self, rewards: np.ndarray, dones: np.ndarray,
                        infos: list[dict[str, Any]]) -> th.Tensor:
        """``progress_weight`` x the env's progress reward on every step that did not end in a
        collision or a success (the +-30 steps get nothing extra). The env's progress is
        ``d_prev - d`` along the gates in order, so this is potential-based shaping with
        phi = -progress_weight x the distance left along the course (gamma taken as 1)."""
        bonus = self.progress_weight * rewards.astype(np.float32)
        for i in np.flatnonzero(dones):
            if not infos[i].get("TimeLimit.truncated", False):
                bonus[i] = 0.0
        return th.as_tensor(bonus) * self.reward_scale

    def _bootstrap_truncated(self, dones: np.ndarray, infos: list[dict[str, Any]]) -> th.Tensor:
        """gamma * V(terminal obs) for copies cut by the time limit (scaled reward units)."""
        extra = th.zeros(len(dones))
        rows = [i for i in np.flatnonzero(dones) if infos[i].get("TimeLimit.truncated", False)]
        if rows:
            term = np.stack([infos[i]["terminal_observation"] for i in rows])
            with th.no_grad():
                v = self.policy.predict_values(th.as_tensor(term, dtype=th.float32)).flatten()
            extra[rows] = self.gamma * v
        return extra

    def _update(self, buf: _Buffers) -> dict[str, float]:
        """PPO's clipped surrogate over ``n_epochs`` passes of shuffled ``batch_size`` batches."""
        policy = self.policy
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizer)
        clip = float(self.clip_range(self._current_progress_remaining))
        data = buf.flat()
        n = data["obs"].shape[0]
        self._params = list(policy.parameters())
        stats: list[th.Tensor] = []  # one (pg, vf, ent, kl, clip) row per minibatch
        for _ in range(self.n_epochs):
            perm = th.randperm(n)
            for start in range(0, n, self.batch_size):
                idx = perm[start : start + self.batch_size]
                stats.append(self._minibatch_step({k: v[idx] for k, v in data.items()}, clip))
            if self.target_kl is not None and float(stats[-1][3]) > 1.5 * self.target_kl:
                break
        self._n_updates += self.n_epochs
        # One read at the end: a .item() per loss term and minibatch cost as much as Adam's step.
        mean = th.stack(stats).mean(dim=0).tolist()
        return dict(zip(("pg", "vf", "ent", "kl", "clip"), mean, strict=True))

    def _minibatch_step(self, mb: dict[str, th.Tensor], clip: float) -> th.Tensor:
        """One gradient step; returns the detached (pg, vf, ent, kl, clip fraction)."""
        values, logp, entropy = self._evaluate(mb["obs"], mb["actions"])
        adv = mb["advantages"]
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        log_ratio = logp - mb["logp"]
        ratio = log_ratio.exp()
        pg_loss = -th.min(adv * ratio, adv * th.clamp(ratio, 1 - clip, 1 + clip)).mean()
        vf_loss = ((values.flatten() - mb["returns"]) ** 2).mean()
        ent = -logp.mean() if entropy is None else entropy.mean()
        loss = pg_loss + self.vf_coef * vf_loss - self.ent_coef * ent
        opt = self.policy.optimizer
        opt.zero_grad()
        loss.backward()
        # The parameter list, not policy.parameters(): walking the module tree every minibatch
        # cost as much as the clipping itself.
        nn.utils.clip_grad_norm_(self._params, self.max_grad_norm)
        opt.step()
        with th.no_grad():
            kl = ((ratio - 1) - log_ratio).mean()
            clipped = ((ratio - 1).abs() > clip).float().mean()
            return th.stack([pg_loss, vf_loss, ent, kl, clipped]).detach()

    def _evaluate(self, obs: th.Tensor, actions: th.Tensor
                  ) -> tuple[th.Tensor, th.Tensor, th.Tensor | None]:
        """``policy.evaluate_actions`` for a diagonal Gaussian, without SB3's distribution
        objects (a third of the update's time at 512-sample batches); anything else goes
        through SB3."""
        p = self.policy
        if not self._lean():
            return p.evaluate_actions(obs, actions)
        latent_pi, latent_vf = p.mlp_extractor(p.extract_features(obs))
        mean = p.action_net(latent_pi)
        log_std = p.log_std.expand_as(mean)
        z = (actions - mean) * th.exp(-log_std)
        logp = (-0.5 * z * z - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=1)
        entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(dim=1)
        return p.value_net(latent_vf), logp, entropy

    def _log(self, stats: dict[str, float], t0: float) -> None:
        elapsed = max(time.perf_counter() - t0, 1e-9)
        rec = self.logger.record
        rec("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        rec("time/total_timesteps", self.num_timesteps)
        rec("train/policy_loss", stats["pg"])
        rec("train/value_loss", stats["vf"])
        rec("train/entropy", stats["ent"])
        rec("train/approx_kl", stats["kl"])
        rec("train/clip_fraction", stats["clip"])
        rec("train/learning_rate", self.policy.optimizer.param_groups[0]["lr"])
        if hasattr(self.policy, "log_std"):
            rec("train/std", float(self.policy.log_std.detach().exp().mean()))
        self.logger.dump(step=self.num_timesteps)


class _Buffers:
    """One rollout as tensors (n_steps, n_envs, ...), and its GAE advantages and returns."""

    def __init__(self, n_steps: int, n_envs: int, obs_space: spaces.Space,
                 act_space: spaces.Space) -> None:
        obs_shape = tuple(obs_space.shape or ())
        act_shape = () if isinstance(act_space, spaces.Discrete) else tuple(act_space.shape or ())
        act_dtype = th.int64 if isinstance(act_space, spaces.Discrete) else th.float32
        self.obs = th.zeros((n_steps, n_envs, *obs_shape))
        self.actions = th.zeros((n_steps, n_envs, *act_shape), dtype=act_dtype)
        self.rewards = th.zeros((n_steps, n_envs))
        self.starts = th.zeros((n_steps, n_envs))
        self.values = th.zeros((n_steps, n_envs))
        self.logp = th.zeros((n_steps, n_envs))
        self.advantages = th.zeros((n_steps, n_envs))
        self.returns = th.zeros((n_steps, n_envs))

    def store(self, t: int, obs: th.Tensor, actions: th.Tensor, rewards: th.Tensor,
              starts: np.ndarray, values: th.Tensor, logp: th.Tensor) -> None:
        self.obs[t] = obs
        self.actions[t] = actions.reshape(self.actions[t].shape)
        self.rewards[t] = rewards
        self.starts[t] = th.as_tensor(starts, dtype=th.float32)
        self.values[t] = values
        self.logp[t] = logp

    def finish(self, last_values: th.Tensor, last_dones: th.Tensor, gamma: float,
               lam: float) -> None:
        """GAE(lambda): ``starts[t]`` marks that obs t began an episode, so step t-1 ended one."""
        n_steps = self.rewards.shape[0]
        gae = th.zeros_like(last_values)
        for t in reversed(range(n_steps)):
            if t == n_steps - 1:
                next_v, next_live = last_values, 1.0 - last_dones
            else:
                next_v, next_live = self.values[t + 1], 1.0 - self.starts[t + 1]
            delta = self.rewards[t] + gamma * next_v * next_live - self.values[t]
            gae = delta + gamma * lam * next_live * gae
            self.advantages[t] = gae
        self.returns = self.advantages + self.values

    def flat(self) -> dict[str, th.Tensor]:
        n = self.rewards.numel()
        return {
            "obs": self.obs.reshape(n, *self.obs.shape[2:]),
            "actions": self.actions.reshape(n, *self.actions.shape[2:]),
            "logp": self.logp.reshape(n),
            "advantages": self.advantages.reshape(n),
            "returns": self.returns.reshape(n),
        }
