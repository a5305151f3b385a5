"""MaxCondDivTransform's other divergences ("kl", "cmmd") against the plain
references of tests/test_estimators.py, over the windows of tests/reference.py."""

from __future__ import annotations

import functools
import warnings

import numpy as np
import pytest
import torch
from envs_for_tests import DriftEnv
from reference import windowed
from tensordict import TensorDict
from test_estimators import cmmd_reference, kl_reference
from torchrl.envs import SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_maxconddiv import MaxCondDivTransform

TAU = 4


def kl_window_reference(xf, yf, xc, yc, k):
    """The conditional KL of the paper's eq. 10; 0 if a half is too small."""
    if len(xf) < k or len(xc) < k + 1:
        return 0.0
    joint_f, joint_c = np.concatenate([xf, yf], 1), np.concatenate([xc, yc], 1)
    return kl_reference(joint_c, joint_f, k) - kl_reference(xc, xf, k)


REFERENCES = {
    "kl": lambda k=1, **_: functools.partial(kl_window_reference, k=k),
    "cmmd": lambda sigma=1.0, sigma_y=None, lam=0.1, **_: (
        lambda *h: cmmd_reference(*h, sigma, sigma if sigma_y is None else sigma_y, lam)
    ),
}
CASES = [
    ("kl", {}),
    ("kl", {"k": 2}),
    ("cmmd", {"sigma": 1.5}),
    ("cmmd", {"sigma": 1.0, "sigma_y": 2.0, "lam": 0.5}),
]


def batched_env(transform):
    fns = [
        functools.partial(DriftEnv, max_steps=m, seed=i) for i, m in enumerate((6, 11))
    ]
    return TransformedEnv(SerialEnv(2, fns), transform)


@pytest.mark.parametrize(("divergence", "options"), CASES)
def test_env_side_equals_the_reference(divergence, options):
    env = batched_env(MaxCondDivTransform(TAU, divergence=divergence, **options))
    assert env.transform.method == "exact"
    check_env_specs(env)
    env.set_seed(0)
    torch.manual_seed(0)
    data = env.rollout(30, break_when_any_done=False)
    assert data["next", "done"].any()
    got = data["next", "intrinsic_reward"][..., 0].double().numpy()
    reference = REFERENCES[divergence](**options)
    for b in range(2):
        row = data[b]
        expected = windowed(
            reference,
            row["observation"].numpy(),
            row["action"].numpy(),
            row["next", "observation"].numpy(),
            row["next", "done"].numpy(),
            TAU,
        )
        assert (np.abs(expected) > 1e-3).mean() > 0.3  # not a zero reward
        np.testing.assert_allclose(got[b], expected, rtol=1e-5, atol=1e-6)
    # forward on the rollout: the same numbers, from fresh windows (it starts
    # at an episode start)
    again = env.transform(data.clone())["next", "intrinsic_reward"]
    torch.testing.assert_close(again, data["next", "intrinsic_reward"])
    assert env.transform.nonfinite_count == 0


def test_kl_small_windows_are_zero():
    # with k = 2 a window needs 2 former and 3 current samples: n >= 5
    env = TransformedEnv(
        DriftEnv(max_steps=50), MaxCondDivTransform(TAU, divergence="kl", k=2)
    )
    env.set_seed(0)
    rewards = env.rollout(8)["next", "intrinsic_reward"][:, 0]
    assert (rewards[:4] == 0).all() and (rewards[4:] != 0).all()


def test_kl_non_finite_rewards_are_zero_counted_and_warned_once():
    # the same transition again and again: every k-NN distance is 0
    transform = MaxCondDivTransform(2, divergence="kl")
    root = TensorDict(
        observation=torch.ones(2, 3), action=torch.ones(2, 1), batch_size=[2]
    )
    nxt = TensorDict(
        observation=torch.ones(2, 3),
        done=torch.zeros(2, 1, dtype=torch.bool),
        reward=torch.zeros(2, 1),
        batch_size=[2],
    )
    with pytest.warns(RuntimeWarning, match="nonfinite_count"):
        rewards = [transform._step(root.clone(), nxt.clone()) for _ in range(3)]
    assert transform.nonfinite_count == 2  # the 3rd step: n = 3, both envs
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning
        rewards.append(transform._step(root.clone(), nxt.clone()))
    assert transform.nonfinite_count == 4
    assert all((r["intrinsic_reward"] == 0).all() for r in rewards)
    state = transform.state_dict()
    assert int(state["nonfinite_count"]) == 4
    restored = MaxCondDivTransform(2, divergence="kl")
    restored.load_state_dict(state)
    assert restored.nonfinite_count == 4
    assert torch.equal(restored.window_state["length"], torch.tensor([4, 4]))


def test_other_divergences_still_raise_on_a_non_finite_reward(monkeypatch):
    transform = MaxCondDivTransform(2, divergence="cmmd")
    nan = functools.partial(torch.full, fill_value=float("nan"))
    transform._windows.exact = lambda xf, *_: nan(xf.shape[:-2], dtype=xf.dtype)
    root = TensorDict(observation=torch.randn(3), action=torch.rand(1))
    nxt = TensorDict(observation=torch.randn(3), done=torch.zeros(1, dtype=torch.bool))
    transform._step(root.clone(), nxt.clone())  # n = 1: no divergence yet
    with pytest.raises(RuntimeError, match="non-finite intrinsic reward"):
        transform._step(root.clone(), nxt.clone())


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"divergence": "kl", "k": 4}, "k < tau"),
        ({"divergence": "kl", "k": 0}, "k must be"),
        ({"divergence": "cmmd", "lam": 0.0}, "lam must be"),
        ({"divergence": "kl", "method": "incremental"}, "method='exact'"),
        ({"divergence": "tv"}, "divergence must be one of"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MaxCondDivTransform(TAU, **kwargs)
