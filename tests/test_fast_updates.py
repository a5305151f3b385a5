"""The fast update paths of the trainers against TorchRL's losses and the
plain formulas (``update_path="fast"`` vs ``"reference"``)."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from torchrl_maxconddiv.trainers import ConfigError, DQNConfig
from torchrl_maxconddiv.trainers.dqn import build_dqn, fast_dqn_steps
from torchrl_maxconddiv.trainers.train_env import make_train_env


def random_dqn_batch(n: int, gen: torch.Generator, p_terminated=0.2) -> TensorDict:
    """Transitions in MountainCar's layout (normalised 2-d observations, 3
    one-hot actions), drawn at random: no env needed."""
    action = torch.nn.functional.one_hot(torch.randint(3, (n,), generator=gen), 3)
    terminated = torch.rand(n, 1, generator=gen) < p_terminated
    return TensorDict(
        {
            "observation_norm": 2 * torch.rand(n, 2, generator=gen) - 1,
            "action": action,
            "next": {
                "observation_norm": 2 * torch.rand(n, 2, generator=gen) - 1,
                "reward": torch.randn(n, 1, generator=gen),
                "terminated": terminated,
                "done": terminated | (torch.rand(n, 1, generator=gen) < 0.1),
            },
        },
        batch_size=[n],
    )


@pytest.fixture(scope="module")
def mountaincar_env():
    env = make_train_env(DQNConfig(env="mountaincar", num_envs=2))
    yield env
    env.close()


def built_dqn(env, seed=0, **options):
    torch.manual_seed(seed)
    config = DQNConfig(env="mountaincar", num_envs=2, **options)
    return config, build_dqn(config, env)


@pytest.mark.parametrize("loss_function", ["smooth_l1", "l2"])
def test_fast_dqn_loss_is_dqnlosss_and_the_td0_formula(mountaincar_env, loss_function):
    config, algorithm = built_dqn(
        mountaincar_env, update_path="fast", loss_function=loss_function
    )
    loss_module = algorithm.state["loss"]
    one_step = {**vars(config), "updates_per_batch": 1}
    steps = fast_dqn_steps(  # (a SoftUpdate copies the online parameters over)
        DQNConfig(**one_step),
        algorithm.policy[0],
        loss_module,
        *_updater_and_optimizer(loss_module, config),
    )
    gen = torch.Generator().manual_seed(1)
    # Target parameters apart from the online ones, so that using one for the
    # other shows.
    target = loss_module.target_value_network_params
    for value in target.values(True, True):
        value.data.add_(0.3 * torch.randn(value.shape, generator=gen))
    batch = random_dqn_batch(config.batch_size, gen)
    with torch.no_grad():
        torchrl_loss = loss_module(batch.clone())["loss"]

    # The plain formula in float64, on copies of both networks.
    q_net = copy.deepcopy(algorithm.policy[0][0].module).double()
    target_net = copy.deepcopy(q_net)
    prefix = ("module", "0", "module")
    for name, param in target_net.named_parameters():
        param.data.copy_(target[(*prefix, *name.split("."))].double())
    obs = batch["observation_norm"].double()
    next_obs = batch["next", "observation_norm"].double()
    chosen = (q_net(obs) * batch["action"]).sum(-1)
    not_terminated = (~batch["next", "terminated"]).double().squeeze(-1)
    td_target = batch["next", "reward"].double().squeeze(-1) + (
        config.gamma * not_terminated * target_net(next_obs).max(-1).values
    )
    error = chosen - td_target
    if loss_function == "l2":
        expected = error.pow(2).mean()
    else:
        expected = torch.where(
            error.abs() < 1, 0.5 * error.pow(2), error.abs() - 0.5
        ).mean()

    class OneBatch:
        def sample(self, size):
            assert size == config.batch_size
            return batch

    fast_loss = steps(OneBatch())[0]
    torch.testing.assert_close(fast_loss.double(), expected, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(fast_loss, torchrl_loss, rtol=1e-6, atol=1e-8)


def _updater_and_optimizer(loss_module, config):
    from torchrl.objectives import SoftUpdate

    updater = SoftUpdate(loss_module, tau=config.target_tau)
    return updater, torch.optim.Adam(loss_module.parameters(), lr=config.lr)


def test_fast_dqn_updates_follow_the_reference_path(mountaincar_env):
    # Same initial networks, same batches, same sampling generator: the two
    # paths draw the same minibatches and take the same steps, up to float
    # rounding (the fused Adam, the foreach clip and target update).
    runs = {}
    for path in ("reference", "fast"):
        config, algorithm = built_dqn(
            mountaincar_env, update_path=path, init_random_frames=0
        )
        gen = torch.Generator().manual_seed(3)
        torch.manual_seed(4)
        losses = [
            algorithm.update(random_dqn_batch(100, gen), frames=100 * (i + 1))
            for i in range(4)
        ]
        loss_module = algorithm.state["loss"]
        runs[path] = (
            [m["train/loss"] for m in losses],
            loss_module.value_network_params.clone(),
            loss_module.target_value_network_params.clone(),
            torch.get_rng_state(),
        )
    ref, fast = runs["reference"], runs["fast"]
    assert len(ref[0]) == 4 and min(ref[0]) > 0
    torch.testing.assert_close(fast[0], ref[0], rtol=1e-4, atol=1e-7)
    for got, want in ((fast[1], ref[1]), (fast[2], ref[2])):
        for key, value in want.items(True, True):
            torch.testing.assert_close(got[key], value, rtol=1e-4, atol=1e-6)
    # the networks moved (the comparison above is not between initial weights)
    initial = built_dqn(mountaincar_env)[1].state["loss"].value_network_params
    moved = max(
        (fast[1][k] - initial[k]).abs().max().item() for k in initial.keys(True, True)
    )
    assert moved > 1e-3
    assert torch.equal(fast[3], ref[3])  # the generator drew the same numbers


def test_update_path_is_checked():
    with pytest.raises(ConfigError, match="update_path"):
        DQNConfig(update_path="quick").check()


def ppo_batch_and_algorithms(**options):
    """One collected Hopper batch and PPO built twice from the same seed."""
    from torchrl.collectors import Collector

    from torchrl_maxconddiv.trainers import PPOConfig
    from torchrl_maxconddiv.trainers.ppo import build_ppo

    algorithms = {}
    for path in ("reference", "fast"):
        torch.manual_seed(0)
        config = PPOConfig(
            env="hopper",
            frames=60,
            num_envs=2,
            traj_length=30,
            minibatch_size=16,
            num_epochs=2,
            hidden=16,
            update_path=path,
            **options,
        )
        env = make_train_env(config)
        algorithms[path] = build_ppo(config, env)
    collector = Collector(
        env,
        algorithms["fast"].policy,
        frames_per_batch=60,
        total_frames=60,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    return batch, algorithms


@pytest.mark.parametrize(
    "options",
    [
        {"variant": "paper"},
        {"variant": "tanh_normal"},
        {"variant": "tanh_normal", "normalize_advantage": True, "entropy_coef": 0.0},
    ],
    ids=["paper", "tanh_normal", "tanh_normal-normalized"],
)
def test_fast_ppo_updates_follow_the_reference_path(options):
    """Two epochs of minibatch steps on the fast path (the loss on tensors,
    fused Adam) and on ClipPPOLoss's: the same logged losses and the same
    parameters after."""
    batch, algorithms = ppo_batch_and_algorithms(**options)
    results = {}
    for path, algorithm in algorithms.items():
        torch.manual_seed(5)  # minibatch order and the entropy's samples
        logged = algorithm.update(batch.clone(), frames=60)
        params = torch.cat(
            [p.detach().flatten() for p in algorithm.policy.parameters()]
        )
        value = algorithm.state["value"]
        params = torch.cat(
            [params, *[p.detach().flatten() for p in value.parameters()]]
        )
        results[path] = (logged, params)
    (ref_logged, ref_params), (fast_logged, fast_params) = (
        results["reference"],
        results["fast"],
    )
    assert set(ref_logged) == set(fast_logged)
    for key in ref_logged:
        torch.testing.assert_close(
            fast_logged[key], ref_logged[key], rtol=1e-4, atol=1e-6
        )
    torch.testing.assert_close(fast_params, ref_params, rtol=1e-4, atol=1e-6)
    torch.manual_seed(0)
    initial = ppo_batch_and_algorithms(**options)[1]["fast"].policy.parameters()
    initial = torch.cat([p.detach().flatten() for p in initial])
    assert (fast_params[: initial.numel()] - initial).abs().max() > 1e-4  # it learned


@pytest.mark.parametrize("variant", ["paper", "tanh_normal"])
def test_fast_ppo_loss_is_clipppoloss_term_by_term(variant):
    """After the networks moved away from the ones that collected the batch
    (ratios and values outside the clip ranges), the tensor loss gives
    ClipPPOLoss's every term and the same gradients."""
    from torchrl.collectors import Collector
    from torchrl.objectives.value import GAE

    from torchrl_maxconddiv.trainers import PPOConfig
    from torchrl_maxconddiv.trainers.ppo import (
        fast_ppo_loss,
        make_ppo_loss,
        make_ppo_modules,
    )
    from torchrl_maxconddiv.trainers.train_env import policy_in_key

    torch.manual_seed(0)
    config = PPOConfig(env="hopper", num_envs=2, hidden=16, variant=variant)
    env = make_train_env(config)
    policy, value = make_ppo_modules(config, env)
    loss_module = make_ppo_loss(config, policy, value, 3)
    collector = Collector(
        env, policy, frames_per_batch=64, total_frames=64,
        auto_register_policy_transforms=False,
    )  # fmt: skip
    batch = next(iter(collector)).reshape(-1)
    collector.shutdown()
    with torch.no_grad():
        GAE(gamma=0.99, lmbda=0.95, value_network=value, average_gae=False)(batch)
        for p in loss_module.parameters():  # move away from the old policy
            p.add_(0.05 * torch.randn_like(p))
        # targets away from the old values: the clipped value's error is then
        # sometimes the larger one, the one the clipped loss keeps
        old = batch["state_value"]
        batch["value_target"] = old + 0.5 * torch.randn_like(old)
    fast = fast_ppo_loss(config, policy, value, loss_module, policy_in_key(env))
    params = list(loss_module.parameters())
    results = []
    for compute in ("reference", "fast"):
        torch.manual_seed(1)  # the tanh-Normal entropy's draw
        if compute == "reference":
            out = loss_module(batch.clone())
            terms = [k for k in out.keys() if k.startswith("loss_")]
            loss = sum(out[k] for k in terms)
            logged = {k: out[k].detach() for k in _PPO_LOGGED if k in out.keys()}
        else:
            loss, logged = fast(batch.clone())
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        grads = [
            torch.zeros_like(p) if g is None else g
            for p, g in zip(params, grads, strict=True)
        ]
        results.append((loss.detach(), logged, torch.cat([g.flatten() for g in grads])))
    (ref_loss, ref_logged, ref_grad), (loss, logged, grad) = results
    assert 0.05 < ref_logged["clip_fraction"] < 0.95  # the clip is exercised
    assert set(logged) == set(ref_logged)
    for key in ref_logged:
        torch.testing.assert_close(logged[key], ref_logged[key], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(grad, ref_grad, rtol=1e-4, atol=1e-6)
    if variant == "paper":  # the value clip changes the critic's loss here
        new = value(batch.clone())["state_value"].detach()
        unclipped = (batch["value_target"] - new).pow(2).mean()
        unclipped = 0.5 * config.critic_coef * unclipped
        assert (ref_logged["loss_critic"] - unclipped).abs() > 1e-3 * unclipped


_PPO_LOGGED = (
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "entropy",
    "kl_approx",
    "clip_fraction",
)


def stacked_dqn_batch(n: int, gen: torch.Generator, key: str, dim: int) -> TensorDict:
    """:func:`random_dqn_batch` with the Q-network's input under ``key``, ``dim``
    wide (the frame stack's ``"observation_stack"``)."""
    batch = random_dqn_batch(n, gen)
    for prefix in ((), ("next",)):
        batch.set((*prefix, key), 2 * torch.rand(n, dim, generator=gen) - 1)
    return batch


@pytest.mark.parametrize(
    "options",
    [
        {"optimizer": "sgd", "lr": 0.05},
        {"optimizer": "sgd", "lr": 0.05, "max_grad_norm": 0, "loss_function": "l2"},
        {"frame_stack": 3},
        {"frame_stack": 2, "optimizer": "sgd", "lr": 0.05, "max_grad_norm": 0},
    ],
    ids=["sgd", "sgd-unclipped-l2", "frame_stack", "frame_stack-sgd-unclipped"],
)
def test_fast_dqn_options_follow_the_reference_path(options):
    # The DQN options of issue 13 (the maze): plain SGD, no clipping, a
    # frame-stacked input. Both paths from the same networks and batches.
    config = DQNConfig(env="mountaincar", num_envs=2, **options)
    env = make_train_env(config)
    from torchrl_maxconddiv.trainers.train_env import policy_in_key

    key = policy_in_key(env)
    dim = env.observation_spec[key].shape[-1]
    assert dim == 2 * options.get("frame_stack", 1)
    runs = {}
    for path in ("reference", "fast"):
        config, algorithm = built_dqn(
            env, update_path=path, init_random_frames=0, **options
        )
        assert algorithm.policy[0].in_keys == [key]
        optimizer = algorithm.state["optimizer"]
        want = (
            torch.optim.SGD if options.get("optimizer") == "sgd" else torch.optim.Adam
        )
        assert type(optimizer) is want
        gen = torch.Generator().manual_seed(3)
        torch.manual_seed(4)
        losses = [
            algorithm.update(stacked_dqn_batch(100, gen, key, dim), 100 * (i + 1))
            for i in range(4)
        ]
        runs[path] = (
            [m["train/loss"] for m in losses],
            algorithm.state["loss"].value_network_params.clone(),
        )
    env.close()
    torch.testing.assert_close(
        runs["fast"][0], runs["reference"][0], rtol=1e-4, atol=1e-7
    )
    initial = built_dqn(env, **options)[1].state["loss"].value_network_params
    moved = 0.0
    for k, value in runs["reference"][1].items(True, True):
        torch.testing.assert_close(runs["fast"][1][k], value, rtol=1e-4, atol=1e-6)
        moved = max(moved, (value - initial[k]).abs().max().item())
    assert moved > 1e-3


@pytest.mark.parametrize("variant", ["paper", "tanh_normal"])
def test_tensor_actor_collects_what_the_probabilistic_actor_collects(variant):
    """A collector with PPO's fast collection policy gives the batch of the
    same collector with the ``ProbabilisticActor``: same keys, same draws,
    bit for bit (partial resets included); outside random exploration it is
    the actor itself."""
    from tensordict.nn import InteractionType, set_interaction_type
    from torchrl.collectors import Collector

    from torchrl_maxconddiv.trainers import PPOConfig
    from torchrl_maxconddiv.trainers.ppo import build_ppo

    batches = {}
    for path in ("reference", "fast"):
        torch.manual_seed(3)
        config = PPOConfig(
            env="hopper", num_envs=2, hidden=16, variant=variant,
            update_path=path,
        )  # fmt: skip
        env = make_train_env(config)
        algorithm = build_ppo(config, env)
        policy = algorithm.collect_policy or algorithm.policy
        assert (path == "fast") == (policy is not algorithm.policy)
        collector = Collector(
            env, policy, frames_per_batch=1100, total_frames=2200,
            auto_register_policy_transforms=False,
        )  # fmt: skip
        batches[path] = torch.cat(list(collector), 0)
        collector.shutdown()
        if path == "fast":
            td = env.reset()
            with set_interaction_type(InteractionType.DETERMINISTIC):
                fast = policy(td.clone())["action"]
                actor = algorithm.policy(td.clone())["action"]
            torch.testing.assert_close(fast, actor, rtol=0, atol=0)
    reference, fast = batches["reference"], batches["fast"]
    assert reference["next", "truncated"].any()  # episodes ended inside
    assert set(fast.keys(True, True)) == set(reference.keys(True, True))
    for key in reference.keys(True, True):
        torch.testing.assert_close(fast[key], reference[key], rtol=0, atol=0)
