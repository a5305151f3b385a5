"""MaxCondDiv reward-free exploration for TorchRL."""

from torchrl_maxconddiv.functional import ccsd, joint_csd, log_gaussian_kernel
from torchrl_maxconddiv.icm import ICMLoss, ICMModule, ICMTransform
from torchrl_maxconddiv.intrinsic import (
    IntrinsicRewardAdapter,
    IntrinsicRewardTransform,
)
from torchrl_maxconddiv.knn_rewards import RE3Transform, RISETransform
from torchrl_maxconddiv.rnd import make_rnd
from torchrl_maxconddiv.transforms import (
    MaxCondDivPostProc,
    MaxCondDivTransform,
    RoundTransform,
    SplitPosition,
)

__all__ = [
    "ICMLoss",
    "ICMModule",
    "ICMTransform",
    "IntrinsicRewardAdapter",
    "IntrinsicRewardTransform",
    "RE3Transform",
    "RISETransform",
    "MaxCondDivPostProc",
    "MaxCondDivTransform",
    "RoundTransform",
    "SplitPosition",
    "ccsd",
    "joint_csd",
    "log_gaussian_kernel",
    "make_rnd",
]
