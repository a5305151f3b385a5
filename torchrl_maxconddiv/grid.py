"""``Grid``: a regular grid over some state dimensions, the unit of the
exploration metrics (pure data: every env's grid lives in the env registry,
:data:`~torchrl_maxconddiv.envs.ENV_FACTS`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Grid"]


@dataclass(frozen=True)
class Grid:
    """A regular grid over some dimensions of the state.

    Args:
        dims: indices of the state dimensions that are discretised.
        lows: lower bound of each dimension's range.
        highs: upper bound of each dimension's range.
        bins: number of cells along each dimension (values outside
            ``[low, high]`` fall in the first or last cell).
    """

    dims: tuple[int, ...]
    lows: tuple[float, ...]
    highs: tuple[float, ...]
    bins: tuple[int, ...]

    def __post_init__(self) -> None:
        for field in ("dims", "lows", "highs", "bins"):
            object.__setattr__(self, field, tuple(getattr(self, field)))
        n = len(self.dims)
        if n == 0 or not len(self.lows) == len(self.highs) == len(self.bins) == n:
            raise ValueError(
                "dims, lows, highs and bins must be non-empty and of one length, got "
                f"{len(self.dims)}, {len(self.lows)}, {len(self.highs)}, "
                f"{len(self.bins)}."
            )
        if len(set(self.dims)) != n or min(self.dims) < 0:
            raise ValueError(f"dims must be distinct and >= 0, got {self.dims}.")
        for lo, hi, b in zip(self.lows, self.highs, self.bins, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"need finite lows < highs, got {lo} and {hi}.")
            if int(b) != b or b < 1:
                raise ValueError(f"bins must be integers >= 1, got {self.bins}.")

    @property
    def n_cells(self) -> int:
        """The number of cells, ``prod(bins)``."""
        return math.prod(self.bins)

    def edges(self) -> list[np.ndarray]:
        """The inner edges of each dimension (``bins - 1`` of them)."""
        return [
            np.linspace(lo, hi, b + 1)[1:-1]
            for lo, hi, b in zip(self.lows, self.highs, self.bins, strict=True)
        ]
