"""The former home of the trainers' helpers: their names, re-exported.

Code written against ``torchrl_maxconddiv.trainers.common`` keeps working; new
code imports from the module that owns each name: :mod:`.config` (options and
checks), :mod:`.train_env` (the envs of a run), :mod:`.resume` (exact state),
:mod:`.run_folder` (files and checkpoints), :mod:`.logs`, :mod:`.evaluate`,
:mod:`.rewards` and :mod:`.loop` (the one training loop).
"""

from __future__ import annotations

from torchrl_maxconddiv.trainers.config import (
    LOGGERS,
    ConfigError,
    RunConfig,
    batch_frames,
    check_choice,
    check_config,
    check_int,
    check_positive,
)
from torchrl_maxconddiv.trainers.evaluate import (
    EVAL_SEED_OFFSET,
    checkpoint_eval,
    evaluate_policy,
    finish_run,
)
from torchrl_maxconddiv.trainers.logs import (
    Progress,
    TrainStats,
    make_logger,
    read_scalars,
    restore_logger,
)
from torchrl_maxconddiv.trainers.loop import (
    checkpoint_due,
    restore_training,
    training_state,
)
from torchrl_maxconddiv.trainers.resume import (
    gym_env_state,
    load_gym_env_state,
    load_rng_state,
    restore_collector,
    rng_state,
    seed_everything,
    snapshot_collector,
)
from torchrl_maxconddiv.trainers.run_folder import (
    CHECKPOINT_VERSION,
    EVAL_STATES,
    CheckpointError,
    CheckpointVersionError,
    RunFolder,
    load_checkpoint,
    load_episodes,
    save_episodes,
    write_json,
)
from torchrl_maxconddiv.trainers.train_env import (
    ResumableEnv,
    make_eval_env,
    make_train_env,
    policy_in_key,
    random_policy,
)

__all__ = [
    "CHECKPOINT_VERSION",
    "EVAL_SEED_OFFSET",
    "EVAL_STATES",
    "LOGGERS",
    "CheckpointError",
    "CheckpointVersionError",
    "ConfigError",
    "Progress",
    "ResumableEnv",
    "RunConfig",
    "RunFolder",
    "TrainStats",
    "batch_frames",
    "check_choice",
    "check_config",
    "check_int",
    "check_positive",
    "checkpoint_due",
    "checkpoint_eval",
    "evaluate_policy",
    "finish_run",
    "gym_env_state",
    "load_checkpoint",
    "load_episodes",
    "load_gym_env_state",
    "load_rng_state",
    "make_eval_env",
    "make_logger",
    "make_train_env",
    "policy_in_key",
    "random_policy",
    "read_scalars",
    "restore_collector",
    "restore_logger",
    "restore_training",
    "rng_state",
    "save_episodes",
    "seed_everything",
    "snapshot_collector",
    "training_state",
    "write_json",
]
