"""SB3-compatible algorithms the thesis uses beyond SB3's own, and the thesis' hyperparameters."""

from training.algos.dqn_family import (
    D3QN,
    PERDQN,
    DuelingDQNPolicy,
    DuelingQNetwork,
    double_dqn_targets,
    dueling_aggregate,
)
from training.algos.hparams import DEVIATIONS, thesis_hparams
from training.algos.per import (
    PrioritizedReplayBuffer,
    PrioritizedReplayBufferSamples,
    importance_weights,
)
from training.algos.registry import (
    ALGO_SPECS,
    ALGOS,
    CONTINUOUS_ALGOS,
    DISCRETE_ALGOS,
    AlgoSpec,
    algo_class,
    spec,
)
from training.algos.sum_tree import SumTree
from training.algos.vecppo import VecPPO

__all__ = [
    "ALGOS",
    "ALGO_SPECS",
    "CONTINUOUS_ALGOS",
    "D3QN",
    "DEVIATIONS",
    "DISCRETE_ALGOS",
    "PERDQN",
    "AlgoSpec",
    "DuelingDQNPolicy",
    "DuelingQNetwork",
    "PrioritizedReplayBuffer",
    "PrioritizedReplayBufferSamples",
    "SumTree",
    "VecPPO",
    "algo_class",
    "double_dqn_targets",
    "dueling_aggregate",
    "importance_weights",
    "spec",
    "thesis_hparams",
]
