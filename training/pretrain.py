"""Warm start: DAgger from the scripted oracle, before reinforcement learning.

Why: from a random initialisation the actors' mean action is ~0, so the first policies fly in
random directions, crash into the gates' -30 often, and settle in a local optimum that drifts
towards the gate and dithers in front of it until the time limit (docs/training.md has the
measurement). The scripted oracle (``training.envs.oracle``) flies 100 % of
those episodes but reads the world's truth; the policy only sees the contract observation (the
Kalman prediction). DAgger (Ross et al. 2011) trains the actor to imitate the oracle *on the
states the actor itself visits*: each round rolls out a mix of oracle and actor (the oracle's
share ``beta`` decays to 0), labels every visited state with the oracle's action, and regresses
the actor's deterministic action onto the aggregated labels. RL then fine-tunes the result.

Works for PPO (Gaussian mean), SAC (tanh-squashed mean) and TD3/DDPG (deterministic actor) on
continuous scenarios, for discrete PPO through a cross-entropy on the oracle's move, and for the
Q-networks (DQN, D3QN, PER) through DQfD's large-margin loss (Q-values are not logits).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from onboard.contract import Scenario

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DaggerConfig:
    """How much imitation before RL."""

    steps: int = 200_000  # environment steps collected over all rounds
    rounds: int = 8
    n_envs: int = 64
    epochs: int = 4  # passes over the aggregated data set per round
    batch_size: int = 512
    learning_rate: float = 1e-3
    beta0: float = 1.0  # oracle share in round 0, decaying linearly to 0 in the last round
    # DART (Laskey et al. 2017): the executed action gets this much Gaussian noise (continuous;
    # discrete: this probability of a random move) while the label stays the oracle's, so the
    # data set covers the states a noisy learner drifts into. Without it straight-line
    # demonstrations (fixed start, static gates) teach no correction, and the imitation breaks
    # under the RL algorithm's own exploration noise (docs/training.md).
    action_noise: float = 0.2
    seed: int = 0
    # SAC only: the actor's log-std head is set to this constant after imitation (an untrained
    # head gives std ~1 before tanh: the first RL episodes would fly noise, not the imitation).
    sac_log_std: float = -2.0

    def __post_init__(self) -> None:
        if self.steps < self.rounds * self.n_envs:
            raise ValueError(f"steps: must be >= rounds x n_envs = {self.rounds * self.n_envs}, "
                             f"got {self.steps}")
        if not 1 <= self.rounds <= 1000:
            raise ValueError(f"rounds: must be in [1, 1000], got {self.rounds}")
        if not 0.0 <= self.beta0 <= 1.0:
            raise ValueError(f"beta0: must be in [0, 1], got {self.beta0}")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ValueError(f"action_noise: must be in [0, 1], got {self.action_noise}")


def _actor_parts(model: Any) -> tuple[list[nn.Parameter], Any]:
    """(parameters to train, obs tensor -> deterministic action tensor or logits)."""
    policy = model.policy
    if hasattr(policy, "mlp_extractor"):  # on-policy ActorCriticPolicy (PPO)
        def forward(obs: torch.Tensor) -> torch.Tensor:
            features = policy.extract_features(obs, policy.pi_features_extractor)
            latent = policy.mlp_extractor.forward_actor(features)
            return policy.action_net(latent)

        params = [*policy.pi_features_extractor.parameters(),
                  *policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
        return list(dict.fromkeys(params)), forward
    if hasattr(model, "q_net"):  # DQN, D3QN, PER: the Q-values, trained with a margin loss
        return list(model.q_net.parameters()), model.q_net
    actor = policy.actor
    if hasattr(actor, "action_dist"):  # SAC: mean through tanh

        def forward_sac(obs: torch.Tensor) -> torch.Tensor:
            mean, _log_std, _ = actor.get_action_dist_params(obs)
            return torch.tanh(mean)

        return list(actor.parameters()), forward_sac
    return list(actor.parameters()), actor  # TD3/DDPG: tanh-ended deterministic actor


def dagger_pretrain(model: Any, scenario: Scenario, env_kwargs: dict[str, Any],
                    cfg: DaggerConfig) -> tuple[dict[str, Any], tuple[np.ndarray, np.ndarray]]:
    """Imitate the oracle in place on ``model``'s actor. Returns (per-round loss and rollout
    success, JSON-safe; the aggregated data set (observations, oracle actions))."""
    from training.envs import GatesVecEnv
    from training.envs.oracle import oracle_actions

    discrete = scenario.actions == "discrete"
    params, forward = _actor_parts(model)
    opt = torch.optim.Adam(params, lr=cfg.learning_rate)
    rng = np.random.default_rng(cfg.seed)
    venv = GatesVecEnv(num_envs=cfg.n_envs, dims=scenario.dims, **env_kwargs)
    # Seeds far from the RL run's (seed .. seed + n_envs) and the evaluation's (1e6 + k).
    venv.seed(500_000 + 1000 * cfg.seed)
    obs = venv.reset()
    per_round = cfg.steps // (cfg.rounds * cfg.n_envs)
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    history = []
    successes = episodes = 0
    for r in range(cfg.rounds):
        beta = cfg.beta0 * (1.0 - r / max(cfg.rounds - 1, 1))
        for _ in range(per_round):
            teacher = oracle_actions(venv.core)
            with torch.no_grad():
                out = forward(torch.as_tensor(obs, dtype=torch.float32)).numpy()
            student = out.argmax(axis=1) if discrete else np.clip(out, -1.0, 1.0)
            use_teacher = rng.random(cfg.n_envs) < beta
            if discrete:
                act = np.where(use_teacher, teacher, student)
                explore = rng.random(cfg.n_envs) < cfg.action_noise
                act = np.where(explore, rng.integers(0, out.shape[1], cfg.n_envs), act)
            else:
                act = np.where(use_teacher[:, None], teacher, student)
                act = np.clip(act + rng.normal(0.0, cfg.action_noise, act.shape), -1.0, 1.0)
            xs.append(obs.copy())
            ys.append(np.asarray(teacher))
            obs, _rew, dones, infos = venv.step(act)
            for i in np.flatnonzero(dones):
                episodes += 1
                successes += bool(infos[i].get("success", False))
        loss = _fit(forward, params, opt, np.concatenate(xs), np.concatenate(ys), cfg, rng, discrete,
                    q_values=hasattr(model, "q_net"))
        history.append({"round": r, "beta": round(beta, 3), "loss": loss,
                        "rollout_success": successes / max(episodes, 1)})
        log.info("dagger round %d: beta %.2f, loss %.4g, rollout success %.3f (%d episodes)",
                 r, beta, loss, successes / max(episodes, 1), episodes)
        successes = episodes = 0
    venv.close()
    actor = getattr(model.policy, "actor", None)
    if actor is not None and isinstance(getattr(actor, "log_std", None), nn.Linear):
        with torch.no_grad():
            actor.log_std.weight.zero_()
            actor.log_std.bias.fill_(cfg.sac_log_std)
    if hasattr(model, "q_net_target"):
        model.q_net_target.load_state_dict(model.q_net.state_dict())
    if hasattr(model.policy, "actor_target"):
        model.policy.actor_target.load_state_dict(model.policy.actor.state_dict())
    data = (np.concatenate(xs), np.concatenate(ys))
    return {"rounds": history, "samples": len(data[0]), "action_noise": cfg.action_noise}, data


def regularise_actor(model: Any, data: tuple[np.ndarray, np.ndarray], bc_weight: float,
                     hold_until_steps: int, batch_size: int = 256, seed: int = 0) -> None:
    """Fine-tuning a warm-started off-policy actor (SAC, TD3, DDPG) without losing it.

    Without this the warm-started actor collapses within a few hundred episodes once it follows
    the gradient of a critic that has only seen the imitated policy's own actions (the
    offline-to-online collapse; docs/training.md has the measurement). Two remedies, both applied
    at the actor optimizer's ``step`` (SB3 has no hook for either; its ``train()`` resets the
    learning rate every call, so a schedule cannot do it):

    * until ``model.num_timesteps`` reaches ``hold_until_steps`` the actor does not move while
      the critic learns the warm-started policy's values;
    * after that every actor step also descends ``bc_weight`` x the mean squared error between
      the actor's deterministic action and the oracle's on a batch of the DAgger data set
      (behaviour-cloning regularisation, as in TD3+BC, Fujimoto & Gu 2021, and DDPG from
      demonstrations, Nair et al. 2018): RL may improve on the oracle but not wander off it.
    """
    if bc_weight < 0.0 or hold_until_steps < 0:
        raise ValueError(f"bc_weight/hold_until_steps: must be >= 0, got {bc_weight}/"
                         f"{hold_until_steps}")
    _params, forward = _actor_parts(model)
    x = torch.as_tensor(data[0], dtype=torch.float32)
    y = torch.as_tensor(data[1], dtype=torch.float32)
    batch = _batches(len(x), batch_size, seed)

    def bc_loss() -> torch.Tensor:
        idx = batch()
        return bc_weight * nn.functional.mse_loss(forward(x[idx]), y[idx])

    _regularise_step(model, model.actor.optimizer, bc_loss if bc_weight > 0.0 and len(x) else None,
                     "train/bc_loss", hold_until_steps)


def _batches(n: int, batch_size: int, seed: int) -> Any:
    """A function drawing ``batch_size`` random indices below ``n`` (its own generator)."""
    gen = torch.Generator().manual_seed(seed)
    return lambda: torch.randint(n, (batch_size,), generator=gen)


def _regularise_step(model: Any, optimizer: torch.optim.Optimizer, extra_loss: Any,
                     log_key: str, hold_until_steps: int = 0) -> None:
    """Wrap ``optimizer.step``: skipped while ``model.num_timesteps < hold_until_steps``;
    otherwise ``extra_loss()``'s gradient is added to the one SB3 just computed, then the step."""
    step = optimizer.step

    def regularised_step(*args: Any, **kwargs: Any) -> Any:
        if model.num_timesteps < hold_until_steps:
            return None
        if extra_loss is not None:
            loss = extra_loss()
            loss.backward()
            model.logger.record(log_key, float(loss.detach()))
        return step(*args, **kwargs)

    optimizer.step = regularised_step


def _fit(forward: Any, params: list[nn.Parameter], opt: torch.optim.Optimizer, x: np.ndarray,
         y: np.ndarray, cfg: DaggerConfig, rng: np.random.Generator, discrete: bool,
         q_values: bool = False) -> float:
    xt = torch.as_tensor(x, dtype=torch.float32)
    yt = torch.as_tensor(y, dtype=torch.int64 if discrete else torch.float32)
    n = len(xt)
    last = float("nan")
    for _ in range(cfg.epochs):
        perm = torch.as_tensor(rng.permutation(n))
        total = 0.0
        for start in range(0, n, cfg.batch_size):
            idx = perm[start:start + cfg.batch_size]
            pred = forward(xt[idx])
            if q_values:  # Q-values are not logits: make the oracle's move the greedy one
                loss = _margin_loss(pred, yt[idx])
            elif discrete:
                loss = nn.functional.cross_entropy(pred, yt[idx])
            else:
                loss = nn.functional.mse_loss(pred, yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        last = total / n
    return last


# --------------------------------------------------------------------------- Q-networks


#: DQfD's large margin l(a_E, a) for a != a_E (Hester et al. 2018).
MARGIN_M = 0.8


def _margin_loss(q: torch.Tensor, labels: torch.Tensor, margin_m: float = MARGIN_M) -> torch.Tensor:
    """DQfD's J_E: max_a [Q(s, a) + m (a != a_E)] - Q(s, a_E), batch mean."""
    margins = torch.full_like(q, margin_m)
    margins.scatter_(1, labels[:, None], 0.0)
    q_expert = q.gather(1, labels[:, None]).squeeze(1)
    return ((q + margins).max(dim=1).values - q_expert).mean()


def regularise_q(model: Any, data: tuple[np.ndarray, np.ndarray], margin_weight: float,
                 margin_m: float = MARGIN_M, batch_size: int = 256, seed: int = 0) -> None:
    """Keep the large-margin loss on the DAgger data in every RL update of ``model``'s
    Q-network (added to SB3's TD gradient at the optimizer's ``step``, like
    ``regularise_actor``), so that TD learning refines the values without unlearning which move
    the oracle makes (DQfD keeps its margin loss on the demonstrations the same way)."""
    if not margin_weight >= 0.0:
        raise ValueError(f"margin_weight: must be >= 0, got {margin_weight}")
    if margin_weight == 0.0:
        return
    obs = torch.as_tensor(data[0], dtype=torch.float32)
    labels = torch.as_tensor(data[1], dtype=torch.int64)
    batch = _batches(len(obs), batch_size, seed)

    def margin_loss() -> torch.Tensor:
        idx = batch()
        return margin_weight * _margin_loss(model.q_net(obs[idx]), labels[idx], margin_m)

    _regularise_step(model, model.policy.optimizer, margin_loss, "train/margin_loss")
