"""Small deterministic envs for the tests (importable by spawned workers)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class DriftEnv(EnvBase):
    """A noisy linear system with a fixed episode length.

    Observation: ``obs_dim`` floats (``dtype``), random normal at reset.
    Action: ``act_dim`` floats in ``[-1, 1]``.
    Step: ``s' = s + a @ W + 0.3 * noise``; reward ``-|s'|``.
    Episode end: terminated after ``max_steps`` steps. ``nan_at`` (a step
    index) makes that step's observation NaN, to test error paths.
    """

    def __init__(
        self,
        max_steps: int = 10,
        obs_dim: int = 3,
        act_dim: int = 2,
        seed: int = 0,
        dtype: torch.dtype = torch.float32,
        nan_at: int | None = None,
        device: str = "cpu",
    ):
        super().__init__(device=device, batch_size=[])
        self.max_steps, self.nan_at, self.obs_dtype = max_steps, nan_at, dtype
        self.observation_spec = Composite(
            observation=Unbounded((obs_dim,), dtype=dtype, device=device)
            if dtype.is_floating_point
            else Bounded(-100, 100, (obs_dim,), dtype=dtype, device=device),
            device=device,
        )
        self.action_spec = Bounded(-1.0, 1.0, (act_dim,), device=device)
        self.reward_spec = Unbounded((1,), device=device)
        self.done_spec = Categorical(2, (1,), dtype=torch.bool, device=device)
        gen = torch.Generator().manual_seed(1234)
        self._weights = torch.randn(act_dim, obs_dim, generator=gen).to(device)
        self._gen = torch.Generator().manual_seed(seed)
        self._count = 0
        self._state = None

    def _noise(self, *shape):
        return torch.randn(*shape, generator=self._gen).to(self.device)

    def _obs(self, state):
        obs = state.to(self.obs_dtype)
        if self.nan_at is not None and self._count == self.nan_at:
            obs = torch.full_like(obs, float("nan"))
        return obs

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        self._count = 0
        self._state = self._noise(self._weights.shape[1])
        done = torch.zeros(1, dtype=torch.bool, device=self.device)
        return TensorDict(
            observation=self._obs(self._state), done=done, terminated=done.clone()
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["action"].float()
        self._state = (
            self._state
            + action @ self._weights
            + 0.3 * self._noise(self._weights.shape[1])
        )
        self._count += 1
        done = torch.tensor([self._count >= self.max_steps], device=self.device)
        return TensorDict(
            observation=self._obs(self._state),
            reward=-self._state.norm().reshape(1),
            done=done,
            terminated=done.clone(),
        )

    def _set_seed(self, seed: int | None):
        self._gen.manual_seed(0 if seed is None else seed)
        return seed
