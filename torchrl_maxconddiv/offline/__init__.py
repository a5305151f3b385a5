"""Exploration data for offline RL: the paper's Table 4 under ExORL's protocol.

An explorer's every transition becomes a dataset
(:mod:`~torchrl_maxconddiv.offline.collect`, the format in
:mod:`~torchrl_maxconddiv.offline.dataset`); TorchRL's CQL, IQL and TD3+BC
learn from its task reward (:mod:`~torchrl_maxconddiv.offline.learners`,
:mod:`~torchrl_maxconddiv.offline.run`); an online agent on the task reward
gives the reference score (:mod:`~torchrl_maxconddiv.offline.online`); and
:mod:`~torchrl_maxconddiv.offline.table4` runs the whole protocol. See
``docs/offline.md``.
"""

from torchrl_maxconddiv.offline.collect import collect, collect_with_policy
from torchrl_maxconddiv.offline.dataset import (
    DatasetError,
    load_dataset,
    load_transitions,
    optimal_task_return,
    read_metadata,
    task_reward,
    write_dataset,
)
from torchrl_maxconddiv.offline.learners import OfflineConfig, build_learner
from torchrl_maxconddiv.offline.online import OnlineConfig, run_online
from torchrl_maxconddiv.offline.run import evaluate_return, run_offline
from torchrl_maxconddiv.offline.table4 import PAPER_TABLE4, table4

__all__ = [
    "PAPER_TABLE4",
    "DatasetError",
    "OfflineConfig",
    "OnlineConfig",
    "build_learner",
    "collect",
    "collect_with_policy",
    "evaluate_return",
    "load_dataset",
    "load_transitions",
    "optimal_task_return",
    "read_metadata",
    "run_offline",
    "run_online",
    "table4",
    "task_reward",
    "write_dataset",
]
