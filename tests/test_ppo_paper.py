"""The paper variant of PPO (``PPOConfig(variant="paper")``, the default):
each behaviour of the reference code (seolhokim/Mujoco-Pytorch) that Table 3
names, checked against a plain float64 formula written here."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import IndependentNormal

from torchrl_maxconddiv.trainers import PPOConfig, config_from_dict
from torchrl_maxconddiv.trainers.obs_scaling import (
    SCALED_KEY,
    ObservationScaler,
    ScaleObservation,
)
from torchrl_maxconddiv.trainers.ppo import (
    build_ppo,
    check_ppo_config,
    make_ppo_loss,
)
from torchrl_maxconddiv.trainers.train_env import make_train_env

FRAMES = 100  # one batch of one env
MINIBATCH = 16


def _config(**options) -> PPOConfig:
    values = dict(
        env="hopper",
        frames=FRAMES,
        traj_length=FRAMES,
        minibatch_size=MINIBATCH,
        num_epochs=2,
        hidden=16,
        seed=3,
    )
    values.update(options)
    return PPOConfig(**values)


def _batch_and_algorithm(**options):
    torch.manual_seed(0)
    config = _config(**options)
    env = make_train_env(config)
    algorithm = build_ppo(config, env)
    collector = Collector(
        env,
        algorithm.policy,
        frames_per_batch=config.frames_per_batch,
        total_frames=config.frames_per_batch,
        auto_register_policy_transforms=False,
    )
    batch = next(iter(collector))
    collector.shutdown()
    return config, batch, algorithm


@pytest.fixture(scope="module")
def collected():
    return _batch_and_algorithm()


def _scaler(algorithm) -> ObservationScaler:
    (scaler,) = {
        id(m): m for m in algorithm.policy.modules() if isinstance(m, ObservationScaler)
    }.values()
    return scaler


def _plain_gae(reward, value, next_value, terminated, done, gamma, lmbda):
    """The reference code's GAE loop, float64, over one env's steps."""
    adv, running = np.zeros(len(reward)), 0.0
    for t in reversed(range(len(reward))):
        if done[t]:
            running = 0.0
        delta = reward[t] + gamma * next_value[t] * (1 - terminated[t]) - value[t]
        running = delta + gamma * lmbda * running
        adv[t] = running
    return adv


def test_defaults_are_the_reference_codes():
    config = PPOConfig()
    assert config.variant == "paper"
    assert config.num_envs == 1
    assert config.frames_per_batch == config.traj_length == 1000
    assert (config.minibatch_size, config.num_epochs) == (64, 10)
    assert (config.reward_scale, config.obs_clip) == (0.1, 5.0)


def test_one_update_matches_the_plain_formulas():
    """Reward / 10, GAE once with the old values, advantages standardised over
    the batch, the statistics updated after the minibatch steps, from a batch
    collected and updated by the run's own pieces."""
    config, batch, algorithm = _batch_and_algorithm()
    scaler = _scaler(algorithm)
    calls = []
    stats_before = scaler.stats.mean.clone()

    original_update = scaler.update

    def spy_update(observations):
        calls.append(("stats", observations.shape))
        original_update(observations)

    scaler.update = spy_update
    step = algorithm.state["actor_optimizer"].step

    def spy_step(*args, **kwargs):
        calls.append("step")
        return step(*args, **kwargs)

    algorithm.state["actor_optimizer"].step = spy_step
    intrinsic = batch.get(("next", "intrinsic_reward")).double().clone()
    obs = batch.get("observation").double().clone()
    algorithm.update(batch, frames=FRAMES)

    # reward / 10 (replace_reward=True: the trained reward is the intrinsic one)
    torch.testing.assert_close(
        batch.get(("next", "reward")).double(), 0.1 * intrinsic, rtol=1e-6, atol=0
    )
    # GAE once, from the values before the update, by the plain loop
    flat = batch.reshape(-1)
    adv = _plain_gae(
        flat.get(("next", "reward")).double().reshape(-1).numpy(),
        flat.get("state_value").double().reshape(-1).numpy(),
        flat.get(("next", "state_value")).double().reshape(-1).numpy(),
        flat.get(("next", "terminated")).reshape(-1).numpy(),
        flat.get(("next", "done")).reshape(-1).numpy(),
        config.gamma,
        config.lmbda,
    )
    expected = (adv - adv.mean()) / (adv.std(ddof=1) + 1e-3)
    got = flat.get("advantage").double().reshape(-1).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-5)
    # the value target is advantage + old value, before standardising
    np.testing.assert_allclose(
        flat.get("value_target").double().reshape(-1).numpy(),
        adv + flat.get("state_value").double().reshape(-1).numpy(),
        rtol=1e-4,
        atol=1e-5,
    )
    # statistics: updated once, after the update, with the raw observations
    steps = config.num_epochs * (FRAMES // MINIBATCH)
    assert calls == ["step"] * steps + [("stats", batch.get("observation").shape)]
    assert torch.equal(stats_before, torch.zeros_like(stats_before))
    flat_obs = obs.reshape(-1, obs.shape[-1]).numpy()
    np.testing.assert_allclose(
        scaler.stats.mean.double().numpy(), flat_obs.mean(0), rtol=1e-4, atol=1e-4
    )
    np.testing.assert_allclose(
        scaler.stats.var.double().numpy(), flat_obs.var(0), rtol=1e-3, atol=1e-3
    )


def test_the_networks_read_the_clipped_normalised_observation(collected):
    config, batch, algorithm = collected
    scaler = _scaler(algorithm)
    gen = torch.Generator().manual_seed(1)
    scaler.update(3.0 + 2.0 * torch.randn(200, batch["observation"].shape[-1]))
    td = batch[:5].clone().reshape(-1)
    td["observation"] = (
        td["observation"] * 40 * torch.rand(td["observation"].shape, generator=gen)
    )
    out = algorithm.policy(td.clone())
    mean = scaler.stats.mean.double()
    std = scaler.stats.var.double().sqrt() + 1e-8
    expected = ((td["observation"].double() - mean) / std).clamp(-5, 5)
    torch.testing.assert_close(out[SCALED_KEY].double(), expected, rtol=1e-5, atol=1e-5)
    assert (expected.abs() == 5).any() and (expected.abs() < 5).any()
    # the critic reads the same statistics (one shared scaler)
    value = algorithm.state["value"]
    torch.testing.assert_close(value(td.clone())[SCALED_KEY], out[SCALED_KEY])


def test_the_policy_is_a_gaussian_with_a_state_independent_trainable_std():
    from tensordict.nn import AddStateIndependentNormalScale

    _, batch, algorithm = _batch_and_algorithm()
    policy = algorithm.policy
    td = batch[:4].clone().reshape(-1)
    td["observation"] = torch.randn(td["observation"].shape)
    dist = policy.get_dist(td)
    assert isinstance(dist, IndependentNormal)  # no tanh
    scale = dist.base_dist.scale
    assert torch.equal(scale, scale[:1].expand_as(scale))  # the same for every state
    (module,) = [
        m for m in policy.modules() if isinstance(m, AddStateIndependentNormalScale)
    ]
    (log_std,) = list(module.parameters())
    assert any(
        p is log_std
        for p in algorithm.state["actor_optimizer"].param_groups[0]["params"]
    )
    torch.testing.assert_close(scale[0], torch.ones_like(scale[0]))  # std 1 at start
    # a Gaussian reaches outside the action box (MuJoCo clamps the controls):
    # with the std alone raised to 3 and loc unchanged
    loc = dist.base_dist.loc.detach()
    assert (loc.abs() < 1).any()
    with torch.no_grad():
        log_std.fill_(math.log(3.0))
    try:
        wide = policy.get_dist(td.clone())
        torch.testing.assert_close(wide.base_dist.loc, loc)
        torch.testing.assert_close(wide.base_dist.scale, torch.full_like(scale, 3.0))
        torch.manual_seed(7)
        with set_exploration_type(ExplorationType.RANDOM):  # as collectors do
            action = policy(td.clone())["action"]
        assert ((action.abs() > 1) & (loc.abs() < 1)).any()  # not squashed
    finally:
        with torch.no_grad():
            log_std.zero_()
    # it trains: one update moves it
    algorithm.update(batch, frames=FRAMES)
    assert (log_std.detach().abs() > 1e-6).any()


def test_losses_are_the_reference_codes(collected):
    """Clipped value loss 0.5 * critic_coef * max(...), entropy bonus on the
    mean entropy over action dims, the clipped ratio objective."""
    config, batch, algorithm = collected
    batch = batch.clone()
    from torchrl.objectives.value import GAE

    value = algorithm.state["value"]
    with torch.no_grad():
        GAE(gamma=0.99, lmbda=0.95, value_network=value, average_gae=False)(batch)
    mb = batch.reshape(-1)[:32].clone()
    gen = torch.Generator().manual_seed(2)
    # old values far from the new ones: the value clip is active on some rows
    mb["state_value"] = mb["state_value"] + torch.randn(
        mb["state_value"].shape, generator=gen
    )
    mb["advantage"] = torch.randn(mb["advantage"].shape, generator=gen)
    mb["action_log_prob"] = mb["action_log_prob"] + 0.3 * torch.randn(
        mb["action_log_prob"].shape, generator=gen
    )
    act_dim = batch["action"].shape[-1]
    loss = make_ppo_loss(config, algorithm.policy, value, act_dim)
    out = loss(mb.clone())

    v = value(mb.clone())["state_value"].double()
    old, ret = mb["state_value"].double(), mb["value_target"].double()
    clipped = old + (v - old).clamp(-0.2, 0.2)
    critic = (
        0.5 * config.critic_coef * torch.maximum((v - ret) ** 2, (clipped - ret) ** 2)
    )
    torch.testing.assert_close(
        out["loss_critic"].double(), critic.mean(), rtol=1e-5, atol=1e-7
    )
    assert not torch.allclose(clipped, v)

    dist = algorithm.policy.get_dist(mb.clone())
    loc, scale = dist.base_dist.loc.double(), dist.base_dist.scale.double()
    per_dim = 0.5 + 0.5 * math.log(2 * math.pi) + scale.log()
    torch.testing.assert_close(
        out["loss_entropy"].double(),
        -config.entropy_coef * per_dim.mean(),
        rtol=1e-5,
        atol=1e-8,
    )
    action = mb["action"].double()
    log_prob = (
        -((action - loc) ** 2) / (2 * scale**2)
        - scale.log()
        - 0.5 * math.log(2 * math.pi)
    ).sum(-1, keepdim=True)
    ratio = (log_prob - mb["action_log_prob"].double().reshape(log_prob.shape)).exp()
    adv = mb["advantage"].double()
    objective = -torch.minimum(ratio * adv, ratio.clamp(0.8, 1.2) * adv).mean()
    torch.testing.assert_close(
        out["loss_objective"].double(), objective, rtol=1e-5, atol=1e-6
    )


def test_minibatches_optimisers_and_gradient_clipping():
    """num_epochs x (frames // minibatch) steps (the short last one dropped);
    the actor and the critic on their own Adam, each gradient clipped apart."""
    config, batch, algorithm = _batch_and_algorithm(max_grad_norm=1e-3)
    actor_opt = algorithm.state["actor_optimizer"]
    critic_opt = algorithm.state["critic_optimizer"]
    actor = {id(p) for g in actor_opt.param_groups for p in g["params"]}
    critic = {id(p) for g in critic_opt.param_groups for p in g["params"]}
    assert actor == {id(p) for p in algorithm.policy.parameters()}
    assert critic == {id(p) for p in algorithm.state["value"].parameters()}
    assert not actor & critic
    norms = {"actor": [], "critic": []}

    def spy(opt, name):
        step = opt.step

        def recorded(*args, **kwargs):
            grads = [p.grad for g in opt.param_groups for p in g["params"]]
            norms[name].append(
                float(torch.linalg.vector_norm(torch.cat([g.flatten() for g in grads])))
            )
            return step(*args, **kwargs)

        opt.step = recorded

    spy(actor_opt, "actor")
    spy(critic_opt, "critic")
    algorithm.update(batch, frames=FRAMES)
    steps = config.num_epochs * (FRAMES // MINIBATCH)
    assert len(norms["actor"]) == len(norms["critic"]) == steps
    # clipped apart: each group's norm is the limit (a joint clip leaves both below)
    np.testing.assert_allclose(norms["actor"], 1e-3, rtol=1e-3)
    np.testing.assert_allclose(norms["critic"], 1e-3, rtol=1e-3)


def test_orthogonal_weights_and_zero_biases(collected):
    _, _, algorithm = collected
    layers = [
        m
        for net in (algorithm.policy, algorithm.state["value"])
        for m in net.modules()
        if isinstance(m, torch.nn.Linear)
    ]
    assert len(layers) == 6
    for layer in layers:
        w = layer.weight.detach().double()
        small = w @ w.T if w.shape[0] <= w.shape[1] else w.T @ w
        torch.testing.assert_close(
            small, torch.eye(small.shape[0], dtype=torch.float64), rtol=0, atol=1e-5
        )
        assert torch.equal(layer.bias, torch.zeros_like(layer.bias))


def test_the_saved_policy_carries_its_statistics(tmp_path):
    """Exact resume is ``test_trainers``'s ``test_ppo_resume_is_identical``
    (the statistics are buffers of the policy and the critic)."""
    from torchrl_maxconddiv.trainers import load_policy
    from torchrl_maxconddiv.trainers.ppo import train_ppo

    config = _config(
        frames=2 * FRAMES, eval_steps=20, checkpoint_eval_steps=0, progress_every=0
    )
    train_ppo(config, tmp_path / "run")
    _, policy = load_policy(tmp_path / "run")
    (scaler,) = [m for m in policy.modules() if isinstance(m, ObservationScaler)]
    assert float(scaler.stats.count) == pytest.approx(2 * FRAMES, abs=1e-3)
    assert (scaler.stats.var != 1).all() and (scaler.stats.mean != 0).all()


def test_bad_options_name_the_field():
    from torchrl_maxconddiv.trainers.config import ConfigError

    for field, value in (
        ("variant", "tanh"),
        ("reward_scale", 0.0),
        ("obs_clip", -1.0),
        ("reward_obs", "normalised"),
    ):
        with pytest.raises(ConfigError, match=field):
            check_ppo_config(_config(**{field: value}))
    for options in (
        {"variant": "tanh_normal"},
        {"method": "rnd"},
        {"method": "msee"},  # its cells are on the raw observations' grid
    ):
        with pytest.raises(ConfigError, match="reward_obs"):
            check_ppo_config(_config(reward_obs="scaled", **options))


def test_the_divergence_can_see_the_scaled_observations():
    """``reward_obs="scaled"``: the env scales the observations before the
    reward with the statistics the networks update (one object), and the
    reward is the float64 estimator's on the scaled observations, not on the
    raw ones."""
    from tests.reference import ccsd_reference

    tau, sigma = 4, 1.0
    torch.manual_seed(0)
    config = _config(reward_obs="scaled", tau=tau, sigma=sigma)
    env = make_train_env(config)
    algorithm = build_ppo(config, env)
    (env_scaler,) = [t for t in env.transform if isinstance(t, ScaleObservation)]
    assert env_scaler.stats is _scaler(algorithm).stats
    gen = torch.Generator().manual_seed(4)
    dim = env.observation_spec["observation"].shape[-1]
    _scaler(algorithm).update(0.5 + 0.3 * torch.randn(64, dim, generator=gen))
    with torch.no_grad():
        rollout = env.rollout(24, algorithm.policy, break_when_any_done=True)[0]
    env.close()
    stats = env_scaler.stats
    std = stats.var.double().sqrt() + 1e-8

    def scaled(obs):
        return ((obs.double() - stats.mean.double()) / std).clamp(-5, 5).numpy()

    s, s2 = scaled(rollout["observation"]), scaled(rollout["next", "observation"])
    raw, raw2 = (
        rollout[k].double().numpy() for k in ("observation", ("next", "observation"))
    )
    a = torch.round(rollout["action"].double(), decimals=2).numpy()  # as the env's
    got = rollout["next", "intrinsic_reward"].double().reshape(-1).numpy()
    width = 2 * tau
    assert len(got) >= width + 4
    for t in range(width - 1, len(got)):
        w = slice(t + 1 - width, t + 1)
        x, y = np.concatenate([s[w], a[w]], -1), s2[w]
        expected = ccsd_reference(x[:tau], y[:tau], x[tau:], y[tau:], sigma)
        assert got[t] == pytest.approx(expected, rel=1e-5, abs=1e-8), t
        xr, yr = np.concatenate([raw[w], a[w]], -1), raw2[w]
        raw_reward = ccsd_reference(xr[:tau], yr[:tau], xr[tau:], yr[tau:], sigma)
        assert abs(raw_reward - expected) > 1e-3 * abs(expected)


def test_runs_before_the_variant_read_back_as_tanh_normal():
    config = config_from_dict(
        {"algorithm": "ppo", "config": {"env": "hopper", "num_envs": 4}}
    )
    assert config.variant == "tanh_normal" and config.num_envs == 4


def test_a_scaled_reward_run_resumes_exactly(tmp_path):
    """The env's statistics are the policy's buffers: a resumed run restores
    them in place, and the rewards after the resume are those of the whole
    run."""
    from tests.test_trainers import assert_same_runs, run_killed_and_resumed, tiny_ppo
    from torchrl_maxconddiv.trainers import train

    config = tiny_ppo(reward_obs="scaled", tau=4, num_envs=1, traj_length=60)
    train(config, tmp_path / "whole")
    run_killed_and_resumed(config, tmp_path / "resumed", kill_after=2)
    assert_same_runs(tmp_path / "whole", tmp_path / "resumed", ("policy", "value"))


# ------------------------------------------------------- frame stack (history)
def test_frame_stack_feeds_the_actor_and_critic_the_history():
    k = 3
    config, batch, algorithm = _batch_and_algorithm(frame_stack=k)
    env = make_train_env(config)
    dim = env.observation_spec["observation"].shape[-1]
    assert algorithm.policy.in_keys == ["observation_stack"]
    assert env.observation_spec["observation_stack"].shape[-1] == k * dim
    stack = batch["observation_stack"][0]  # env 0: [T, k * dim]
    obs = batch["observation"][0]
    # newest last; the older frames are the previous steps' observations
    torch.testing.assert_close(stack[..., -dim:], obs)
    torch.testing.assert_close(stack[1:, -2 * dim : -dim], obs[:-1])
    torch.testing.assert_close(stack[2:, :dim], obs[:-2])
    # the first step repeats the reset observation
    torch.testing.assert_close(stack[0], obs[0].repeat(k))
    first = algorithm.state["policy"].module[0].module[1].module[0].weight
    assert first.shape[-1] == k * dim


def test_frame_stack_resume_is_identical(tmp_path):
    from tests.test_trainers import assert_same_runs, run_killed_and_resumed, tiny_ppo
    from torchrl_maxconddiv.trainers import train

    config = tiny_ppo(variant="paper", frame_stack=2)
    train(config, tmp_path / "whole")
    run_killed_and_resumed(config, tmp_path / "resumed", kill_after=2)
    assert_same_runs(tmp_path / "whole", tmp_path / "resumed", ("policy",))


@pytest.mark.parametrize(
    "options", [dict(frame_stack=0), dict(frame_stack=2, reward_obs="scaled")]
)
def test_bad_frame_stack_names_its_field(options):
    with pytest.raises(ValueError, match="^frame_stack:"):
        check_ppo_config(_config(**options))
