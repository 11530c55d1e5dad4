"""D3QN, PERDQN, the sum tree, the prioritized buffer and the thesis' hyperparameters."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from scipy.stats import chisquare
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.dqn.policies import DQNPolicy
from torch import nn

from training.algos import (
    D3QN,
    PERDQN,
    DuelingDQNPolicy,
    DuelingQNetwork,
    PrioritizedReplayBuffer,
    SumTree,
    double_dqn_targets,
    dueling_aggregate,
    importance_weights,
)
from training.algos.hparams import (
    DEVIATIONS,
    ExpDecaySchedule,
    StepDecaySchedule,
    thesis_hparams,
)
from training.algos.registry import ALGOS, DISCRETE_ALGOS, algo_class, spec

th.set_num_threads(1)


# --- sum tree -------------------------------------------------------------------------------


@pytest.mark.parametrize("capacity", [1, 5, 8, 37])
def test_sum_tree_total_and_find_match_cumsum(capacity: int) -> None:
    rng = np.random.default_rng(capacity)
    tree = SumTree(capacity)
    priorities = rng.uniform(0.0, 3.0, capacity)
    priorities[rng.random(capacity) < 0.3] = 0.0  # some empty slots
    priorities[0] = max(priorities[0], 0.5)  # keep the total positive
    tree.update(np.arange(capacity), priorities)
    assert tree.total == pytest.approx(priorities.sum(), rel=1e-12)
    np.testing.assert_array_equal(tree[np.arange(capacity)], priorities)

    # The leaf found for u is the first whose cumulative sum exceeds u.
    u = rng.uniform(0.0, priorities.sum(), 500)
    expected = np.searchsorted(np.cumsum(priorities), u, side="right")
    np.testing.assert_array_equal(tree.find(u), expected)
    assert np.all(priorities[tree.find(u)] > 0.0)


def test_sum_tree_update_keeps_parents_consistent_with_duplicates() -> None:
    tree = SumTree(6)
    tree.update(np.arange(6), np.ones(6))
    tree.update(np.array([2, 2, 4]), np.array([5.0, 7.0, 0.0]))  # last write wins for slot 2
    np.testing.assert_array_equal(tree[np.arange(6)], [1, 1, 7, 1, 0, 1])
    assert tree.total == pytest.approx(11.0)
    tree.update(5, 3.0)  # the scalar fast path keeps the parents too
    assert tree.total == pytest.approx(13.0)
    for node in range(1, tree.n_leaves):
        assert tree.nodes[node] == pytest.approx(tree.nodes[2 * node] + tree.nodes[2 * node + 1])


def test_sum_tree_rejects_bad_input() -> None:
    tree = SumTree(4)
    with pytest.raises(IndexError, match="index"):
        tree.update(4, 1.0)
    with pytest.raises(ValueError, match="priority"):
        tree.update(0, -1.0)
    with pytest.raises(ValueError, match="total priority is 0"):
        tree.sample_stratified(3)


def test_sum_tree_never_returns_beyond_total() -> None:
    tree = SumTree(5)
    tree.update(np.arange(3), [1.0, 2.0, 3.0])  # slots 3, 4 stay empty
    found = tree.find(np.array([6.0, 6.0 + 1e-9, 100.0]))
    np.testing.assert_array_equal(found, [2, 2, 2])


def test_stratified_sampling_frequencies_follow_priorities() -> None:
    rng = np.random.default_rng(1234)
    capacity = 12
    priorities = rng.uniform(0.1, 5.0, capacity)
    tree = SumTree(capacity)
    tree.update(np.arange(capacity), priorities)
    draws = np.concatenate([tree.sample_stratified(64, rng) for _ in range(400)])
    counts = np.bincount(draws, minlength=capacity)
    expected = priorities / priorities.sum() * draws.size
    assert chisquare(counts, expected).pvalue > 0.01
    # The same test must reject uniform frequencies, or it could not fail.
    uniform = np.full(capacity, draws.size / capacity)
    assert chisquare(counts, uniform).pvalue < 1e-6


# --- prioritized replay buffer --------------------------------------------------------------


def _buffer(n_transitions: int, n_envs: int = 1, **kwargs: float) -> PrioritizedReplayBuffer:
    buffer = PrioritizedReplayBuffer(
        64,
        spaces.Box(-np.inf, np.inf, (2,), np.float32),
        spaces.Discrete(4),
        device="cpu",
        n_envs=n_envs,
        **kwargs,
    )
    for pos in range(n_transitions):
        # obs encodes (pos, env) so a sample can be traced back to its slot.
        obs = np.array([[pos, env] for env in range(n_envs)], dtype=np.float32)
        buffer.add(
            obs,
            obs + 0.5,
            np.zeros(n_envs),
            np.full(n_envs, float(pos)),
            np.zeros(n_envs),
            [{} for _ in range(n_envs)],
        )
    return buffer


def test_importance_weights_hand_computed() -> None:
    # |delta| = 1, 4, 9, 16 with alpha 0.5 -> p^alpha = 1, 2, 3, 4 -> P = .1, .2, .3, .4
    buffer = _buffer(4, alpha=0.5, beta0=0.5, eps=1e-12)
    buffer.update_priorities(np.arange(4), np.array([1.0, -4.0, 9.0, -16.0]))
    samples = buffer._get_prioritized_samples(np.array([1, 3]))
    # N P = 0.8, 1.6 -> w = (0.8)^-0.5, (1.6)^-0.5 -> normalised: 1, sqrt(0.5)
    np.testing.assert_allclose(samples.weights.numpy().ravel(), [1.0, np.sqrt(0.5)], rtol=1e-6)
    samples = buffer._get_prioritized_samples(np.array([0, 1, 2, 3]))
    raw = np.array([0.4, 0.8, 1.2, 1.6]) ** -0.5
    np.testing.assert_allclose(samples.weights.numpy().ravel(), raw / raw.max(), rtol=1e-6)
    np.testing.assert_allclose(importance_weights([0.25] * 3, 4, 0.7), [1.0, 1.0, 1.0])


def test_new_transitions_enter_at_max_priority_and_beta_anneals() -> None:
    buffer = _buffer(3, alpha=0.6)
    buffer.update_priorities(np.arange(3), np.array([0.5, 3.0, 0.1]))
    assert buffer.max_priority == pytest.approx(3.0 + buffer.eps)
    buffer.add(np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1), np.zeros(1), np.zeros(1), [{}])
    assert buffer.tree[3] == pytest.approx((3.0 + buffer.eps) ** 0.6)
    assert buffer.tree[0] == pytest.approx((0.5 + buffer.eps) ** 0.6)
    assert buffer.anneal_beta(0.0) == pytest.approx(0.1)
    assert buffer.anneal_beta(0.5) == pytest.approx(0.55)
    assert buffer.anneal_beta(2.0) == pytest.approx(1.0)


def test_multi_env_samples_come_from_their_slots() -> None:
    buffer = _buffer(10, n_envs=3)
    assert buffer.n_transitions() == 30
    np.random.seed(0)
    samples = buffer.sample(200)
    pos, env = np.divmod(samples.leaf_indices, 3)
    np.testing.assert_array_equal(samples.observations.numpy(), np.stack([pos, env], axis=1))
    np.testing.assert_array_equal(samples.rewards.numpy().ravel(), pos)
    # All 30 cells start at the same priority, so all are reachable.
    assert len(set(samples.leaf_indices.tolist())) == 30


def test_buffer_rejects_bad_config() -> None:
    with pytest.raises(ValueError, match="alpha"):
        _buffer(0, alpha=1.5)
    with pytest.raises(ValueError, match="optimize_memory_usage"):
        PrioritizedReplayBuffer(
            8, spaces.Box(-1, 1, (2,)), spaces.Discrete(2), optimize_memory_usage=True,
            handle_timeout_termination=False,
        )


# --- networks and targets -------------------------------------------------------------------


def test_dueling_aggregation_hand_computed() -> None:
    q = dueling_aggregate(th.tensor([[2.0], [0.5]]), th.tensor([[1.0, 2.0, 3.0], [-1.0, 1.0, 3.0]]))
    np.testing.assert_allclose(q.numpy(), [[1.0, 2.0, 3.0], [-1.5, 0.5, 2.5]])


def test_dueling_network_with_hand_set_weights() -> None:
    policy = DuelingDQNPolicy(
        spaces.Box(-10, 10, (1,), np.float32), spaces.Discrete(2), lambda _: 1e-3, net_arch=[1]
    )
    net = policy.q_net
    assert isinstance(net, DuelingQNetwork)
    with th.no_grad():
        trunk = net.trunk[0]
        trunk.weight.fill_(2.0)
        trunk.bias.fill_(0.0)  # h = relu(2 s)
        net.value_stream[0].weight.fill_(1.0)
        net.value_stream[0].bias.fill_(1.0)  # V = h + 1
        net.advantage_stream[0].weight.copy_(th.tensor([[1.0], [-1.0]]))
        net.advantage_stream[0].bias.copy_(th.tensor([0.0, 4.0]))  # A = (h, 4 - h)
        q = net(th.tensor([[3.0]]))
    # h = 6, V = 7, A = (6, -2), mean 2 -> Q = (11, 3)
    np.testing.assert_allclose(q.numpy(), [[11.0, 3.0]])


def _linear(weights: list[float]) -> nn.Linear:
    layer = nn.Linear(1, len(weights))
    with th.no_grad():
        layer.weight.copy_(th.tensor(weights).reshape(-1, 1))
        layer.bias.zero_()
    return layer


def test_double_dqn_target_hand_computed() -> None:
    online = _linear([1.0, 2.0])  # s' = 1 -> (1, 2): picks action 1
    target = _linear([5.0, 3.0])  # s' = 1 -> (5, 3): scores action 1 at 3 (max would be 5)
    y = double_dqn_targets(
        online,
        target,
        next_observations=th.tensor([[1.0], [1.0], [-1.0]]),
        rewards=th.tensor([[1.0], [2.0], [0.0]]),
        dones=th.tensor([[0.0], [1.0], [0.0]]),
        discounts=0.9,
    )
    # Row 3: s' = -1 -> online (-1, -2) picks 0, target (-5, -3) scores it at -5.
    np.testing.assert_allclose(y.numpy().ravel(), [1.0 + 0.9 * 3.0, 2.0, 0.9 * -5.0])


# --- algorithms: learn, save, load ----------------------------------------------------------


def _small(kwargs: dict) -> dict:
    # Thesis kwargs shrunk so learn(300) takes a second on one core.
    return kwargs | {
        "buffer_size": 1000,
        "batch_size": 32,
        "learning_starts": 50,
        "policy_kwargs": kwargs["policy_kwargs"] | {"net_arch": [32, 32]},
    }


@pytest.mark.parametrize("algo_name", ["d3qn", "per"])
def test_learn_save_load_round_trip(algo_name: str, tmp_path) -> None:
    cls = algo_class(algo_name)
    assert cls is {"d3qn": D3QN, "per": PERDQN}[algo_name]
    env = gym.make("CartPole-v1")
    kwargs = _small(thesis_hparams(algo_name, "2d", total_timesteps=300))
    model = cls("MlpPolicy", env, seed=3, **kwargs)
    model.learn(300)
    assert model.num_timesteps == 300
    assert model._n_updates > 0

    obs = np.random.default_rng(0).normal(size=(16, 4)).astype(np.float32)
    with th.no_grad():
        q_before = model.q_net(th.as_tensor(obs)).numpy()
    model.save(tmp_path / "model.zip")
    loaded = cls.load(tmp_path / "model.zip", env=env)
    with th.no_grad():
        q_after = loaded.q_net(th.as_tensor(obs)).numpy()
    np.testing.assert_allclose(q_after, q_before, rtol=1e-6)
    assert loaded.loss == "mse"
    assert type(loaded.policy) is type(model.policy)
    assert loaded.lr_schedule(0.0) == pytest.approx(model.lr_schedule(0.0))
    loaded.learn(60, reset_num_timesteps=False)  # a loaded model keeps training

    if algo_name == "d3qn":
        assert isinstance(model.policy, DuelingDQNPolicy)
    else:
        assert type(model.policy) is DQNPolicy  # listing 4.3: FCQ, a plain Q-network
        buffer = model.replay_buffer
        assert isinstance(buffer, PrioritizedReplayBuffer)
        assert buffer.beta == pytest.approx(1.0, abs=0.01)  # annealed over the budget
        leaves = buffer.tree[np.arange(buffer.n_transitions())]
        # TD errors were written back: priorities are no longer all the initial one.
        assert len(np.unique(leaves)) > 10


def test_perdqn_with_vec_env_and_dueling_head() -> None:
    venv = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    model = PERDQN(
        "DuelingMlpPolicy", venv, buffer_size=400, batch_size=32, learning_starts=40,
        policy_kwargs={"net_arch": [16]}, seed=0,
    )
    model.learn(200)
    assert isinstance(model.policy, DuelingDQNPolicy)
    assert model.replay_buffer.n_transitions() == 200


def test_perdqn_rejects_plain_buffer() -> None:
    from stable_baselines3.common.buffers import ReplayBuffer

    with pytest.raises(ValueError, match="replay_buffer_class"):
        PERDQN("MlpPolicy", "CartPole-v1", replay_buffer_class=ReplayBuffer)


# --- thesis hyperparameters -----------------------------------------------------------------


class _BoxEnv(gym.Env):
    """The smallest continuous env with the 2D/3D action sizes of the contract."""

    def __init__(self, n_actions: int) -> None:
        self.observation_space = spaces.Box(-1, 1, (3,), np.float32)
        self.action_space = spaces.Box(-1, 1, (n_actions,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, False, False, {}


#: the algorithms whose registry hyperparameters are the thesis' listings (vecppo has its own)
THESIS_ALGOS = [a for a in ALGOS if spec(a).hparams_source == "training.algos.hparams.thesis_hparams"]


@pytest.mark.parametrize("algo_name", THESIS_ALGOS)
@pytest.mark.parametrize("dims", ["2d", "3d"])
def test_thesis_hparams_construct_their_algorithm(algo_name: str, dims: str) -> None:
    if algo_name in DISCRETE_ALGOS and dims == "3d":
        with pytest.raises(ValueError, match="continuous only"):
            thesis_hparams(algo_name, dims)
        return
    env = gym.make("CartPole-v1") if algo_name in DISCRETE_ALGOS else _BoxEnv(int(dims[0]))
    kwargs = thesis_hparams(algo_name, dims, total_timesteps=200_000)
    model = algo_class(algo_name)("MlpPolicy", env, **kwargs)
    assert model.gamma == kwargs["gamma"]
    assert DEVIATIONS[algo_name], "every algorithm documents its deviations"


def test_thesis_hparams_values_from_listings() -> None:
    d3qn = thesis_hparams("d3qn", "2d", total_timesteps=200_000)
    assert (d3qn["gamma"], d3qn["tau"], d3qn["batch_size"]) == (0.995, 0.01, 512)
    assert d3qn["exploration_fraction"] == pytest.approx(0.5)  # 100k decay steps of 200k
    per = thesis_hparams("per", "2D")
    assert per["replay_buffer_kwargs"] == {"alpha": 0.6, "beta0": 0.1}
    ppo3 = thesis_hparams("ppo", "3d", n_envs=4)
    assert ppo3["n_steps"] * 4 == ppo3["batch_size"] == 6000
    assert 1.5 * ppo3["target_kl"] == pytest.approx(0.02)
    with pytest.raises(ValueError, match="algo"):
        thesis_hparams("a2c", "2d")
    with pytest.raises(ValueError, match="dims"):
        thesis_hparams("ppo", "4d")


def test_schedules() -> None:
    lr = ExpDecaySchedule(5e-4, 2e-4, decay_steps=100, total_timesteps=400)
    assert lr(1.0) == pytest.approx(5e-4)
    assert lr(0.875) == pytest.approx(np.sqrt(5e-4 * 2e-4))  # halfway through the decay
    assert lr(0.75) == pytest.approx(2e-4)
    assert lr(0.0) == pytest.approx(2e-4)
    step = StepDecaySchedule(1.0, 0.5, step_every_steps=10, total_timesteps=100)
    assert [step(p) for p in (1.0, 0.91, 0.9, 0.75)] == pytest.approx([1.0, 1.0, 0.5, 0.25])


@pytest.mark.parametrize("algo_name", ["d3qn", "per"])
def test_learn_on_kfrl_gates_2d(algo_name: str) -> None:
    import training.envs  # noqa: F401  (registers the ids)

    env = gym.make("kfrl/Gates2D-v0", actions="discrete")
    kwargs = _small(thesis_hparams(algo_name, "2d", total_timesteps=300))
    model = algo_class(algo_name)("MlpPolicy", env, seed=1, **kwargs)
    model.learn(300)
    action, _ = model.predict(env.observation_space.sample(), deterministic=True)
    assert env.action_space.contains(int(action))
