"""SB3-compatible algorithms the thesis uses beyond SB3's own, and the thesis' hyperparameters."""

from training.algos.dqn_family import (
    D3QN,
    PERDQN,
    DuelingDQNPolicy,
    DuelingQNetwork,
    double_dqn_targets,
    dueling_aggregate,
)
from training.algos.hparams import DEVIATIONS, algo_class, thesis_hparams
from training.algos.per import (
    PrioritizedReplayBuffer,
    PrioritizedReplayBufferSamples,
    importance_weights,
)
from training.algos.sum_tree import SumTree
from training.algos.vecppo import VecPPO

__all__ = [
    "D3QN",
    "DEVIATIONS",
    "PERDQN",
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
    "thesis_hparams",
]
