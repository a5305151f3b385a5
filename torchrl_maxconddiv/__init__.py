"""MaxCondDiv reward-free exploration for TorchRL."""

from torchrl_maxconddiv.functional import ccsd, joint_csd, log_gaussian_kernel
from torchrl_maxconddiv.transforms import (
    MaxCondDivPostProc,
    MaxCondDivTransform,
    RoundTransform,
)

__all__ = [
    "MaxCondDivPostProc",
    "MaxCondDivTransform",
    "RoundTransform",
    "ccsd",
    "joint_csd",
    "log_gaussian_kernel",
]
