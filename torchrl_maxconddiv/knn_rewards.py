r"""RE3 and RISE: k-NN state-entropy rewards in a fixed random encoder's space.

Two baselines of the paper (its Fig. 5 and Table 4), as TorchRL transforms on
the package's reward contract
(:class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardTransform`):

- :class:`RE3Transform` (Seo et al. 2021, "State Entropy Maximization with
  Random Encoders for Efficient Exploration"): :math:`r = \log(1 + d_k)`;
- :class:`RISETransform` (Yuan et al. 2022, "Rényi State Entropy Maximization
  for Exploration Acceleration"): :math:`r = d_k^{1 - \alpha}`;

where :math:`d_k` is the distance from the embedding :math:`e = f(s_{t+1})` of
the state just reached to its ``k``-th nearest neighbour among the embeddings
of the same env's last ``memory_size`` states, and :math:`f` is a randomly
initialised MLP that is never trained.

The sample set (which the papers leave to the implementation): each env's own
FIFO memory of its last ``memory_size`` next-states, kept across episode ends
and resets (state entropy is a property of the policy's visitation, not of one
episode), as RLeXplore's per-env storage does. With fewer than ``k`` states in
the memory the reward is 0. Neither the observations nor the rewards are
normalised (RLeXplore scales both by running statistics; TorchRL's
``VecNormV2`` and reward scaling transforms do that in a pipeline).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_maxconddiv.estimators import knn_distances, re3_reward, rise_reward
from torchrl_maxconddiv.intrinsic import IntrinsicRewardTransform

__all__ = ["RE3Transform", "RISETransform"]


def _check_int(name: str, value, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}.")
    return value


def random_encoder(
    in_features: int, latent_dim: int, hidden: int, seed: int
) -> nn.Sequential:
    """The fixed random MLP ``in -> hidden -> ReLU -> latent``, its weights drawn
    from ``seed`` (the global RNG is not touched) and never trained."""
    gen = torch.Generator().manual_seed(seed)
    layers = [nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, latent_dim)]
    for layer in layers[::2]:
        bound = 1.0 / math.sqrt(layer.in_features)  # nn.Linear's default range
        with torch.no_grad():
            layer.weight.uniform_(-bound, bound, generator=gen)
            layer.bias.uniform_(-bound, bound, generator=gen)
    encoder = nn.Sequential(*layers)
    encoder.requires_grad_(False)
    return encoder


class _KNNEntropyTransform(IntrinsicRewardTransform):
    """The shared machinery of :class:`RE3Transform` and :class:`RISETransform`."""

    def __init__(
        self,
        k: int = 3,
        *,
        memory_size: int = 1000,
        latent_dim: int = 128,
        hidden: int = 256,
        seed: int = 0,
        observation_keys: NestedKey | Sequence[NestedKey] = "observation",
        out_key: NestedKey = "intrinsic_reward",
        reward_key: NestedKey = "reward",
        replace_reward: bool = False,
        beta: float | None = None,
        extrinsic_reward_key: NestedKey = "extrinsic_reward",
        done_key: NestedKey = "done",
        reset_key: NestedKey | None = None,
    ) -> None:
        super().__init__(
            observation_keys=observation_keys,
            out_key=out_key,
            reward_key=reward_key,
            replace_reward=replace_reward,
            beta=beta,
            extrinsic_reward_key=extrinsic_reward_key,
            done_key=done_key,
            reset_key=reset_key,
        )
        self.k = _check_int("k", k, 1)
        self.memory_size = _check_int("memory_size", memory_size, 1)
        if self.k > self.memory_size:
            raise ValueError(
                f"k ({k}) must be <= memory_size ({memory_size}): the k-th "
                "neighbour is searched in the memory."
            )
        self.latent_dim = _check_int("latent_dim", latent_dim, 1)
        self.hidden = _check_int("hidden", hidden, 1)
        self.seed = _check_int("seed", seed, 0)
        self.encoder: nn.Module | None = None  # built at the first step
        # per env: the memory's embeddings, how many are held, where the next goes
        self.register_buffer("_memory", torch.zeros(0))
        self.register_buffer("_memory_len", torch.zeros(0, dtype=torch.long))
        self.register_buffer("_memory_pos", torch.zeros(0, dtype=torch.long))

    # ----------------------------------------------------------------- maths
    def _reward_from_distance(self, distance: Tensor) -> Tensor:
        raise NotImplementedError

    def _encode(self, states: Tensor) -> Tensor:
        if self.encoder is None:
            self.encoder = random_encoder(
                states.shape[-1], self.latent_dim, self.hidden, self.seed
            ).to(states.device)
        elif self.encoder[0].in_features != states.shape[-1]:
            raise RuntimeError(
                f"{self._name}: the encoder reads {self.encoder[0].in_features} "
                f"features, this step has {states.shape[-1]}: one instance serves "
                "one env."
            )
        weight = self.encoder[0].weight
        with torch.no_grad():
            return self.encoder(states.to(weight.dtype))

    def _push(self, memory, length, pos, embedding) -> Tensor:
        """Rewards of ``embedding`` ``[N, latent]`` against ``memory``, then the
        embeddings pushed in (in place)."""
        filled = torch.arange(self.memory_size, device=memory.device) < length[:, None]
        dist = knn_distances(embedding.unsqueeze(-2), memory, self.k, mask=filled)
        dist = dist.squeeze(-1)
        reward = torch.where(
            torch.isfinite(dist),
            self._reward_from_distance(dist.clamp_max(torch.finfo(dist.dtype).max)),
            torch.zeros_like(dist),
        )
        rows = torch.arange(memory.shape[0], device=memory.device)
        memory[rows, pos] = embedding
        pos.copy_((pos + 1) % self.memory_size)
        length.copy_((length + 1).clamp_max(self.memory_size))
        return reward

    def _fresh(self, n: int, device) -> tuple[Tensor, Tensor, Tensor]:
        weight = self.encoder[0].weight
        return (
            torch.zeros(
                n, self.memory_size, self.latent_dim, dtype=weight.dtype, device=device
            ),
            torch.zeros(n, dtype=torch.long, device=device),
            torch.zeros(n, dtype=torch.long, device=device),
        )

    # ----------------------------------------------------------------- hooks
    def _intrinsic_step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        batch_shape = next_tensordict.batch_size
        states = self._features(next_tensordict, "next")
        self._check_finite(
            **{f"observation {self.observation_keys} at time t+1": states}
        )
        n = batch_shape.numel()
        embedding = self._encode(states.reshape(n, -1))
        if self._memory_len.shape != batch_shape:
            if self._memory_len.any():
                raise RuntimeError(
                    f"{self._name} holds memories for batch shape "
                    f"{tuple(self._memory_len.shape)} but this step has "
                    f"{tuple(batch_shape)}: one instance serves one env of a fixed "
                    "batch size. Build one transform per env, or call reset_memory() "
                    "first."
                )
            memory, length, pos = self._fresh(n, states.device)
            self._memory = memory.reshape(*batch_shape, *memory.shape[1:])
            self._memory_len = length.reshape(batch_shape)
            self._memory_pos = pos.reshape(batch_shape)
        memory = self._memory.view(n, self.memory_size, self.latent_dim)
        length, pos = self._memory_len.view(n), self._memory_pos.view(n)
        return self._push(memory, length, pos, embedding).reshape(batch_shape)

    def _state_batch_shape(self) -> torch.Size | None:
        return None  # the memory is kept across resets: nothing to forget

    def _reset_state(self, reset: Tensor) -> None:
        pass  # never called: _state_batch_shape is None

    def _intrinsic_trajectory(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> Tensor:
        states = self._features(next_tensordict, "next")
        self._check_finite(
            **{f"observation {self.observation_keys} at time t+1": states}
        )
        batch = tensordict.batch_size
        n, t_len = batch[:-1].numel(), batch[-1]
        embedding = self._encode(states.reshape(n, t_len, -1))
        memory, length, pos = self._fresh(n, states.device)
        rewards = [
            self._push(memory, length, pos, embedding[:, t]) for t in range(t_len)
        ]
        return torch.stack(rewards, -1).reshape(batch)

    def reset_memory(self) -> None:
        """Forgets every env's memory and its shape (e.g. to reuse it elsewhere)."""
        for name in ("_memory", "_memory_len", "_memory_pos"):
            setattr(self, name, getattr(self, name).new_zeros(0))

    # ------------------------------------------------------- saving, loading
    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # The buffers and the encoder are shaped lazily: take the saved shapes.
        for name in ("_memory", "_memory_len", "_memory_pos"):
            value = state_dict.get(prefix + name)
            if isinstance(value, Tensor):
                current = getattr(self, name)
                setattr(self, name, current.new_empty(value.shape, dtype=value.dtype))
        weight = state_dict.get(prefix + "encoder.0.weight")
        if isinstance(weight, Tensor) and self.encoder is None:
            self.encoder = random_encoder(
                weight.shape[1], self.latent_dim, self.hidden, self.seed
            )
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(k={self.k}, memory_size={self.memory_size}, "
            f"latent_dim={self.latent_dim}, observation_keys={self.observation_keys}, "
            f"out_key={self.out_key!r})"
        )


class RE3Transform(_KNNEntropyTransform):
    r"""RE3's intrinsic reward, :math:`\log(1 + d_k)`, at each step.

    Seo et al. (2021), "State Entropy Maximization with Random Encoders for
    Efficient Exploration". :math:`d_k` is the distance, in the space of a
    fixed random encoder, from the state just reached to its ``k``-th nearest
    neighbour among the env's last ``memory_size`` states (module docstring:
    the sample set).

    Args:
        k (int): the neighbour rank. Defaults to 3 (RE3's paper).

    Keyword Args:
        memory_size (int): states kept per env. Defaults to 1000 (RLeXplore's
            storage).
        latent_dim (int): the encoder's output size. Defaults to 128.
        hidden (int): the encoder's hidden width. Defaults to 256.
        seed (int): the encoder's weights. Defaults to 0.
        observation_keys, out_key, reward_key, replace_reward, beta,
            extrinsic_reward_key, done_key, reset_key: the reward contract,
            see :class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardTransform`.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), RE3Transform(k=3))
        >>> rollout = env.rollout(10)
        >>> r = rollout["next", "intrinsic_reward"]
        >>> r.shape, float(r[:3].abs().sum()), bool((r[3:] > 0).all())
        (torch.Size([10, 1]), 0.0, True)
    """

    _name = "RE3Transform"

    def _reward_from_distance(self, distance: Tensor) -> Tensor:
        return re3_reward(distance)


class RISETransform(_KNNEntropyTransform):
    r"""RISE's intrinsic reward, :math:`d_k^{1 - \alpha}`, at each step.

    Yuan et al. (2022), "Rényi State Entropy Maximization for Exploration
    Acceleration in Reinforcement Learning": the k-NN estimate of the Rényi
    entropy of order :math:`\alpha` of the state distribution. Everything else
    is as in :class:`RE3Transform`.

    Args:
        k (int): the neighbour rank. Defaults to 3.

    Keyword Args:
        alpha (float): the Rényi order, ``> 0`` and ``!= 1``. Defaults to 0.5
            (RLeXplore's).
        memory_size, latent_dim, hidden, seed, observation_keys, out_key,
            reward_key, replace_reward, beta, extrinsic_reward_key, done_key,
            reset_key: see :class:`RE3Transform`.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> env = TransformedEnv(GymEnv("Pendulum-v1"), RISETransform(alpha=0.5))
        >>> r = env.rollout(10)["next", "intrinsic_reward"]
        >>> bool((r[3:] > 0).all())
        True
    """

    _name = "RISETransform"

    def __init__(self, k: int = 3, *, alpha: float = 0.5, **kwargs) -> None:
        super().__init__(k, **kwargs)
        if isinstance(alpha, bool) or not isinstance(alpha, Real):
            raise ValueError(f"alpha must be a real number, got {alpha!r}.")
        if not (math.isfinite(alpha) and alpha > 0 and alpha != 1):
            raise ValueError(f"alpha must be finite, > 0 and != 1, got {alpha!r}.")
        self.alpha = float(alpha)

    def _reward_from_distance(self, distance: Tensor) -> Tensor:
        return rise_reward(distance, self.alpha)
