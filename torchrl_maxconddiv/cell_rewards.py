"""``CellRewardTransform``: a reward read from a per-cell table, on the contract.

The env-side reward of the mixture baselines (``--method msee``,
``--method maxrenyi``): each step's reward is the entry of a table for the
step's cell, the next state's cell (a state table, MSEE) or the cell of
``(s_t, a_t)`` (a state-action table, MaxRényi). The transform only reads the
table; the mixture driver
(:mod:`torchrl_maxconddiv.trainers.mixture`) writes it between the policies it
trains (:meth:`CellRewardTransform.set_table`). It keeps no per-env state.

Examples:
    >>> import torch
    >>> from torchrl_maxconddiv.envs import make_env
    >>> from torchrl_maxconddiv.envs.factory import env_facts
    >>> grid = env_facts("maze").grid
    >>> reward = CellRewardTransform(grid, torch.arange(400.0), replace_reward=True)
    >>> env = make_env("maze", maxconddiv=False).append_transform(reward)
    >>> data = env.rollout(3)
    >>> cells = data["next", "observation"]
    >>> expected = cells[:, 0] * 20 + cells[:, 1]
    >>> bool((data["next", "reward"].squeeze(-1) == expected).all())
    True
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_maxconddiv.density import action_cells, grid_cells, grid_edges
from torchrl_maxconddiv.grid import Grid
from torchrl_maxconddiv.intrinsic import IntrinsicRewardTransform

__all__ = ["CellRewardTransform"]


class CellRewardTransform(IntrinsicRewardTransform):
    """The reward of a cell, looked up in a table (MSEE's and MaxRényi's).

    Args:
        grid (Grid): the state cells (the env's evaluation grid).
        table (Tensor): ``[grid.n_cells]`` (a state table: the reward of the
            cell of :math:`s_{t+1}`) or ``[grid.n_cells, n_action_cells]`` (a
            state-action table: the reward of the cells of
            :math:`(s_t, a_t)`). Finite.

    Keyword Args:
        action_low, action_high (Tensor, optional): the bounds of a box action
            space, cut into ``action_bins`` cells per dimension; ``None``:
            one-hot actions, one cell each. Only for a state-action table.
        action_bins (int): cells per box action dimension. Defaults to 2.
        **contract: the reward contract's keyword arguments
            (``observation_keys``, ``action_key``, ``out_key``,
            ``reward_key``, ``replace_reward``, ``beta``,
            ``extrinsic_reward_key``, ``done_key``, ``reset_key``), see
            :class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardTransform`.
    """

    _name = "CellRewardTransform"

    def __init__(
        self,
        grid: Grid,
        table: Tensor,
        *,
        action_low: Tensor | None = None,
        action_high: Tensor | None = None,
        action_bins: int = 2,
        **contract,
    ) -> None:
        super().__init__(**contract)
        if not isinstance(grid, Grid):
            raise TypeError(f"grid must be a Grid, got {type(grid).__name__}.")
        if (action_low is None) != (action_high is None):
            raise ValueError("give both action_low and action_high, or neither.")
        if int(action_bins) != action_bins or action_bins < 1:
            raise ValueError(
                f"action_bins must be an integer >= 1, got {action_bins!r}."
            )
        self.grid = grid
        self._edges = grid_edges(grid)  # once, not at every step
        self.action_bins = int(action_bins)
        self.register_buffer(
            "action_low", None if action_low is None else torch.as_tensor(action_low)
        )
        self.register_buffer(
            "action_high", None if action_high is None else torch.as_tensor(action_high)
        )
        self.register_buffer("table", self._checked(table))

    @property
    def state_action(self) -> bool:
        """Whether the table is indexed by ``(s_t, a_t)`` (else by ``s_{t+1}``)."""
        return self.table.dim() == 2

    def _checked(self, table: Tensor) -> Tensor:
        table = torch.as_tensor(table)
        if not table.is_floating_point():
            raise ValueError(f"table must be floating, got {table.dtype}.")
        if table.dim() not in (1, 2) or table.shape[0] != self.grid.n_cells:
            raise ValueError(
                f"table must be [{self.grid.n_cells}] or [{self.grid.n_cells}, "
                f"n_action_cells] (the grid's cells first), got {tuple(table.shape)}."
            )
        if not torch.isfinite(table).all():
            raise ValueError("table holds NaN or inf.")
        return table.clone()

    def set_table(self, table: Tensor) -> None:
        """Replaces the table (same shape as the current one)."""
        table = self._checked(table)
        if table.shape != self.table.shape:
            raise ValueError(
                f"table must keep its shape {tuple(self.table.shape)}, got "
                f"{tuple(table.shape)}."
            )
        self.table.copy_(table)

    def _intrinsic_step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        if self.state_action:
            states = self._features(tensordict, "step's input")
            where = "at time t"
        else:
            states = self._features(next_tensordict, "next")
            where = "at time t+1"
        self._check_finite(**{f"observation {self.observation_keys} {where}": states})
        cells = grid_cells(states, self.grid, self._edges)
        if not self.state_action:
            return self.table[cells]
        actions, n_actions = action_cells(
            self._action(tensordict),
            low=self.action_low,
            high=self.action_high,
            bins=self.action_bins,
        )
        if n_actions != self.table.shape[1]:
            raise ValueError(
                f"{self._name}: {n_actions} action cells, but the table has "
                f"{self.table.shape[1]} columns."
            )
        return self.table[cells, actions]

    def _state_batch_shape(self) -> torch.Size | None:
        return None  # no per-env state

    def _reset_state(self, reset: Tensor) -> None:
        pass  # never called: _state_batch_shape is None

    def _intrinsic_trajectory(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        return self._intrinsic_step(tensordict, next_tensordict)

    def __repr__(self) -> str:
        kind = "state-action" if self.state_action else "state"
        return (
            f"{type(self).__name__}({kind} table {tuple(self.table.shape)}, "
            f"out_key={self.out_key!r})"
        )
