"""Exploration datasets, the offline learners and the Table 4 protocol."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import Bounded, OneHot

from torchrl_maxconddiv.cli import main
from torchrl_maxconddiv.offline import (
    DatasetError,
    OfflineConfig,
    build_learner,
    collect,
    load_dataset,
    load_transitions,
    read_metadata,
    run_offline,
    task_reward,
    write_dataset,
)
from torchrl_maxconddiv.offline.dataset import KEYS
from torchrl_maxconddiv.offline.online import OnlineConfig, run_online
from torchrl_maxconddiv.trainers import ConfigError, default_config, train

# MountainCar truncates at 500 steps: 700 frames on one env hold a whole
# (truncated) episode and a partial one.
FRAMES = 700
OPTIONS = dict(
    num_envs=1,
    frames_per_batch=100,
    init_random_frames=100,
    checkpoint_every=200,
    eval_steps=50,
    checkpoint_eval_steps=0,
    progress_every=0,
)


def _rows(n_episodes_lengths, obs_dim=3, act_dim=2, truncate_last_full=True):
    """Hand-made rows: episodes of the given lengths, the last one partial."""
    gen = torch.Generator().manual_seed(0)
    parts = []
    for episode, length in enumerate(n_episodes_lengths):
        obs = torch.randn(length + 1, obs_dim, generator=gen)
        done = torch.zeros(length, 1, dtype=torch.bool)
        truncated = torch.zeros(length, 1, dtype=torch.bool)
        if episode < len(n_episodes_lengths) - 1 and truncate_last_full:
            truncated[-1] = done[-1] = True
        parts.append(
            TensorDict(
                {
                    "observation": obs[:-1],
                    "action": torch.rand(length, act_dim, generator=gen),
                    "episode": torch.full((length,), episode),
                    "step": torch.arange(length),
                    "next": {
                        "observation": obs[1:],
                        "reward": torch.randn(length, 1, generator=gen),
                        "terminated": torch.zeros(length, 1, dtype=torch.bool),
                        "truncated": truncated,
                        "done": done,
                    },
                },
                [length],
            )
        )
    return torch.cat(parts)


def _forget(run, *key) -> None:
    """Deletes ``key`` (a path of keys) from ``run``'s ``config.json``, as a
    run saved before that option existed."""
    path = run / "config.json"
    saved = json.loads(path.read_text())
    parent = saved
    for k in key[:-1]:
        parent = parent[k]
    del parent[key[-1]]
    path.write_text(json.dumps(saved))


def _assert_same(a: TensorDict, b: TensorDict) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape, key
        assert torch.equal(x, y), key


# ------------------------------------------------------------------ format
class TestDataset:
    def test_written_and_read_back_bit_for_bit(self, tmp_path):
        rows = _rows([5, 7, 3])  # two truncated episodes, one partial
        write_dataset(tmp_path / "ds", rows, {"env": "hopper", "method": "x"})
        back = load_transitions(tmp_path / "ds")
        _assert_same(rows, back)
        assert back.get(("next", "truncated")).sum() == 2
        buffer = load_dataset(tmp_path / "ds", batch_size=4)
        assert len(buffer) == 15 and buffer.sample().shape == (4,)
        meta = read_metadata(tmp_path / "ds")
        assert (meta["transitions"], meta["episodes"], meta["method"]) == (15, 3, "x")
        assert not list(tmp_path.glob(".ds.tmp*"))  # the staging folder is gone

    def test_a_missing_or_damaged_dataset_is_one_line_naming_the_path(
        self, tmp_path, capsys
    ):
        with pytest.raises(DatasetError, match="no such folder") as info:
            load_dataset(tmp_path / "nothing")
        assert str(tmp_path / "nothing") in str(info.value)
        (tmp_path / "empty").mkdir()
        with pytest.raises(DatasetError, match="no metadata.json"):
            load_dataset(tmp_path / "empty")

        write_dataset(tmp_path / "ds", _rows([4, 4]), {"env": "hopper"})
        data = tmp_path / "ds" / "data" / "observation.memmap"
        raw = bytearray(data.read_bytes())
        raw[3] ^= 0xFF
        data.write_bytes(bytes(raw))
        with pytest.raises(DatasetError, match="damaged") as info:
            load_dataset(tmp_path / "ds")
        assert str(data) in str(info.value) and "\n" not in str(info.value)
        data.write_bytes(bytes(raw[:-4]))  # cut short
        with pytest.raises(DatasetError, match="truncated"):
            load_dataset(tmp_path / "ds", verify=False)
        (tmp_path / "ds" / "metadata.json").write_text("{not json")
        with pytest.raises(DatasetError, match="unreadable"):
            load_dataset(tmp_path / "ds")

        code = main(
            ["offline", "--dataset", str(tmp_path / "ds"), "--steps", "2"]
            + ["--out", str(tmp_path / "run")]
        )
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1
        assert err.startswith("maxconddiv offline: error:") and "ds" in err

    def test_task_reward_is_the_goal_on_the_maze_and_the_env_reward_elsewhere(self):
        obs = torch.tensor([[19.0, 19.0], [19.0, 18.0]])
        env_reward = torch.tensor([[0.5], [0.5]])
        assert task_reward("maze", obs, env_reward).squeeze(-1).tolist() == [1, 0]
        assert task_reward("hopper", obs, env_reward).squeeze(-1).tolist() == [0.5] * 2


# ------------------------------------------------------------------ collect
@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A MountainCar collection, and the batches the same training gave."""
    root = tmp_path_factory.mktemp("collect")
    meta = collect("mountaincar", "maxconddiv", FRAMES, root / "ds", options=OPTIONS)
    batches = []
    config = default_config("mountaincar", "maxconddiv", frames=FRAMES, **OPTIONS)
    train(config, root / "ref", on_batch=lambda b, f: batches.append(b.clone()))
    return root, meta, batches


class TestCollect:
    def test_every_transition_with_the_task_reward_and_truncation(self, collected):
        root, meta, batches = collected
        data = load_transitions(root / "ds")
        flat = torch.cat([b.reshape(-1) for b in batches])
        order = torch.sort(flat["collector", "traj_ids"], stable=True).indices
        ref = flat[order]
        assert meta["transitions"] == FRAMES and meta["env"] == "mountaincar"
        assert meta["method"] == "maxconddiv" and meta["seed"] == 0
        assert (
            "git_commit" in meta
            and (root / "ds" / "explorer" / "metrics.json").is_file()
        )
        for ours, theirs in [
            ("observation", "observation"),
            ("action", "action"),
            (("next", "observation"), ("next", "observation")),
            (("next", "reward"), ("next", "extrinsic_reward")),  # not intrinsic
            (("next", "terminated"), ("next", "terminated")),
            (("next", "truncated"), ("next", "truncated")),
            (("next", "done"), ("next", "done")),
        ]:
            assert torch.equal(data[ours], ref[theirs]), ours
        # one whole episode truncated at 500 steps, then a partial one
        assert data["episode"].tolist() == [0] * 500 + [1] * 200
        assert data["step"].tolist() == list(range(500)) + list(range(200))
        truncated = data["next", "truncated"].squeeze(-1)
        assert truncated.nonzero().squeeze(-1).tolist() == [499]
        assert not data["next", "done"][-1]
        assert (data["next", "reward"] == -1).all()
        # within an episode, each next observation is the following observation
        same = data["episode"][1:] == data["episode"][:-1]
        assert torch.equal(
            data["next", "observation"][:-1][same], data["observation"][1:][same]
        )

    def test_an_interrupted_collection_resumes_to_the_same_dataset(self, collected):
        root, _, _ = collected
        out = root / "resumed"
        assert (
            collect(
                "mountaincar",
                "maxconddiv",
                FRAMES,
                out,
                options=OPTIONS,
                stop_after_batches=3,  # a checkpoint at 200 frames, killed at 300
            )
            is None
        )
        assert not out.exists()  # never half a dataset
        chunks = sorted(
            p.name for p in (root / "resumed.partial" / "batches").iterdir()
        )
        assert chunks[-1] == "frames_000000000300"
        collect("mountaincar", "maxconddiv", FRAMES, out, options=OPTIONS)
        _assert_same(load_transitions(root / "ds"), load_transitions(out))
        assert not (root / "resumed.partial").exists()
        with pytest.raises(FileExistsError):
            collect("mountaincar", "maxconddiv", FRAMES, out, options=OPTIONS)


MSEE_OPTIONS = dict(OPTIONS, mixture_policies=3, density_steps=50)


def test_a_mixture_collection_keeps_its_density_rollouts(tmp_path):
    """MSEE's density rollouts (2 x 50 of its 700 frames) are in the dataset
    after the collector's 600 frames, as the rollouts the training made, with
    their steps and task reward; a collection killed after the second
    rollout (and after its last checkpoint) resumes to the same dataset."""
    config = default_config("mountaincar", "msee", frames=FRAMES, **MSEE_OPTIONS)
    rollouts, batches = {}, []
    train(
        config,
        tmp_path / "ref",
        on_batch=lambda b, f: batches.append(b.clone()),
        on_rollout=lambda i, d: rollouts.setdefault(i, d.clone()),
    )
    assert sorted(rollouts) == [0, 1] and sum(b.numel() for b in batches) == 600
    meta = collect("mountaincar", "msee", FRAMES, tmp_path / "ds", options=MSEE_OPTIONS)
    assert meta["transitions"] == FRAMES and meta["density_frames"] == 100
    data = load_transitions(tmp_path / "ds")
    for index in (0, 1):
        rows = data[600 + 50 * index : 650 + 50 * index]
        ref = rollouts[index]
        for key in ("observation", "action", ("next", "observation")):
            assert torch.equal(rows[key], ref[key].to(rows[key].dtype)), key
        assert torch.equal(rows[("next", "done")], ref[("next", "done")])
        assert rows["step"].tolist() == list(range(50))
        assert (rows["next", "reward"] == -1).all()
        assert len(set(rows["episode"].tolist())) == 1  # an episode of its own
    assert not set(data["episode"][600:].tolist()) & set(data["episode"][:600].tolist())
    out = tmp_path / "resumed"
    kwargs = dict(options=MSEE_OPTIONS)
    assert (
        collect("mountaincar", "msee", FRAMES, out, stop_after_batches=3, **kwargs)
        is None
    )
    partial = tmp_path / "resumed.partial" / "rollouts"
    assert sorted(p.name for p in partial.iterdir()) == ["rollout_0000", "rollout_0001"]
    collect("mountaincar", "msee", FRAMES, out, **kwargs)
    _assert_same(data, load_transitions(out))
    for key in data.keys(True, True):
        assert torch.equal(data[key], load_transitions(out)[key]), key


# ---------------------------------------------------------------- learners
def _chain(actions, gamma=0.9):
    """States 0, 1, 2: action 1 moves right, action 0 stays; entering 2 pays 1
    and terminates. The rows of every (state < 2, action in ``actions``)."""
    rows = []
    for s in (0, 1):
        for a in actions:
            s2 = s + 1 if a == 1 else s
            rows.append((s, a, s2, float(s2 == 2), s2 == 2))
    s, a, s2, r, t = map(list, zip(*rows, strict=True))
    n = len(rows)
    term = torch.tensor(t).unsqueeze(-1)
    return TensorDict(
        {
            "observation": torch.tensor(s, dtype=torch.float32).unsqueeze(-1),
            "action": torch.nn.functional.one_hot(torch.tensor(a), 2),
            "next": {
                "observation": torch.tensor(s2, dtype=torch.float32).unsqueeze(-1),
                "reward": torch.tensor(r).unsqueeze(-1),
                "terminated": term,
                "done": term.clone(),
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
            },
        },
        [n],
    )


def _chain_q(gamma, policy_weights=None):
    """Float64 value iteration on the chain: Q* (``policy_weights`` None) or the
    Q of the stochastic policy ``policy_weights[a]`` (policy evaluation)."""
    q = np.zeros((2, 2), dtype=np.float64)
    for _ in range(2000):
        v = q.max(1) if policy_weights is None else q @ np.asarray(policy_weights)
        new = np.empty_like(q)
        for s in (0, 1):
            new[s, 0] = gamma * v[s]
            new[s, 1] = 1.0 if s == 1 else gamma * v[s + 1]
        q = new
    return q


def _fit(algo, data, steps=600, **options):
    torch.manual_seed(0)
    config = OfflineConfig(
        algo=algo,
        hidden=(32,),
        batch_size=data.shape[0],
        lr=1e-2,
        target_tau=0.1,
        gamma=0.9,
        **options,
    )
    learner = build_learner(config, 1, OneHot(2), torch.zeros(1), torch.ones(1))
    for _ in range(steps):
        learner.step(data.clone())
    return learner.q_values(torch.tensor([[0.0], [1.0]])).double().numpy()


class TestLearners:
    def test_cql_without_penalty_learns_the_optimal_q(self):
        q = _fit("cql", _chain([0, 1]), cql_weight=0.0)
        np.testing.assert_allclose(q, _chain_q(0.9), atol=0.02)

    def test_iql_at_expectile_half_learns_the_behaviour_q(self):
        q = _fit("iql", _chain([0, 1]), iql_expectile=0.5)
        np.testing.assert_allclose(q, _chain_q(0.9, [0.5, 0.5]), atol=0.03)

    def test_cql_keeps_the_unseen_action_below_the_behaviour(self):
        q = _fit("cql", _chain([1]), cql_weight=1.0)  # action 0 never in the data
        np.testing.assert_allclose(q[:, 1], _chain_q(0.9)[:, 1], atol=0.02)
        assert (q[:, 0] < q[:, 1] - 1.0).all(), q

    @pytest.mark.parametrize("algo", ["cql", "iql", "td3bc"])
    def test_continuous_learners_step(self, algo):
        torch.manual_seed(0)
        data = _rows([20, 12])
        config = OfflineConfig(algo=algo, hidden=(16,), batch_size=32)
        spec = Bounded(-1.0, 1.0, shape=(2,))
        learner = build_learner(config, 3, spec, torch.zeros(3), torch.ones(3))
        metrics = [learner.step(data.clone()) for _ in range(4)][-1]
        assert metrics and all(np.isfinite(v) for v in metrics.values())
        action = learner.policy(TensorDict({"observation": torch.zeros(5, 3)}, [5]))
        assert action["action"].shape == (5, 2) and action["action"].abs().max() <= 1
        assert learner.q_values(torch.zeros(5, 3), torch.zeros(5, 2)).shape == (5, 1)

    def test_continuous_cql_loops_over_its_q_networks_as_vmap_would(self):
        """The loop (the default) and TorchRL's vmap make the same steps."""
        data = _rows([20, 12])
        config = OfflineConfig(algo="cql", hidden=(16, 16), batch_size=32)
        spec = Bounded(-1.0, 1.0, shape=(2,))
        loc, scale = torch.randn(3), torch.rand(3) + 0.5
        runs = {}
        for vmap in (False, True):
            torch.manual_seed(0)
            learner = build_learner(config, 3, spec, loc, scale, vmap=vmap)
            assert learner.loss.deactivate_vmap is not vmap
            torch.manual_seed(1)  # the same sampled actions both ways
            logs = [learner.step(data.clone()) for _ in range(5)]
            params = [p.detach().flatten() for p in learner.loss.parameters()]
            runs[vmap] = (logs, torch.cat(params).double())
        (logs_loop, loop), (logs_vmap, ref) = runs[False], runs[True]
        torch.testing.assert_close(loop, ref, rtol=1e-5, atol=1e-6)
        for a, b in zip(logs_loop, logs_vmap, strict=True):
            assert a.keys() == b.keys()
            np.testing.assert_allclose(list(a.values()), list(b.values()), rtol=1e-5)

    def test_bad_options_name_the_field(self):
        with pytest.raises(ConfigError, match="steps"):
            OfflineConfig(steps=0).check()
        with pytest.raises(ConfigError, match="algo: td3bc needs continuous"):
            build_learner(
                OfflineConfig(algo="td3bc"), 1, OneHot(2), torch.zeros(1), torch.ones(1)
            )

    def test_offline_run_resumes_to_the_same_scores(self, collected, tmp_path):
        root, _, _ = collected
        config = OfflineConfig(
            steps=8,
            eval_every=4,
            eval_episodes=1,
            hidden=(16,),
            batch_size=32,
            checkpoint_every=2,
        )
        whole = run_offline(root / "ds", config, tmp_path / "a")
        assert (
            run_offline(root / "ds", config, tmp_path / "b", stop_after_steps=5) is None
        )
        again = run_offline(root / "ds", config, tmp_path / "b")
        assert again["score"] == whole["score"] and again["steps"] == 8
        ref = {"online": -100.0, "random": -500.0}
        normed = run_offline(root / "ds", config, tmp_path / "c", reference=ref)
        assert normed["normalized_score"] == (normed["score"] + 500.0) / 400.0

    def test_a_finished_run_is_scored_again_by_a_new_reference(
        self, collected, tmp_path
    ):
        """The reference is bookkeeping, not an option of the run: a finished
        run read back against another online score (one trained longer) is
        not refused nor trained again; its normalised scores follow it."""
        root, _, _ = collected
        config = OfflineConfig(
            steps=4, eval_every=2, eval_episodes=1, hidden=(16,), batch_size=32
        )
        rng = np.random.default_rng()
        first = {"online": float(rng.uniform(-200, -100)), "random": -500.0}
        ran = run_offline(root / "ds", config, tmp_path / "r", reference=first)
        saved = (tmp_path / "r" / "metrics.json").read_text()
        later = {"online": float(rng.uniform(-90, 0)), "random": -450.0}
        again = run_offline(root / "ds", config, tmp_path / "r", reference=later)
        assert (tmp_path / "r" / "metrics.json").read_text() == saved  # not rerun
        assert again["score"] == ran["score"]
        assert again["reference"] == later
        for key, raw in (
            ("normalized_score", "score"),
            ("best_normalized_score", "best_score"),
        ):
            want = (ran[raw] - later["random"]) / (later["online"] - later["random"])
            assert again[key] == pytest.approx(want, rel=1e-12)
        plain = run_offline(root / "ds", config, tmp_path / "r")
        assert plain["normalized_score"] == ran["normalized_score"]  # as saved


# ------------------------------------------------------------------ table4
def smoke_table4_args(methods: str, out) -> list[str]:
    """A table4 command of a few hundred frames and steps on MountainCar."""
    return [
        "table4", "--envs", "mountaincar", "--methods", methods,
        "--seeds", "0", "--frames", "300", "--steps", "10", "--online-frames", "200",
        "--eval-episodes", "1", "--small", "--quiet", "--out", str(out),
    ]  # fmt: skip


def test_smoke_table4_runs_and_continues(tmp_path, capsys):
    args = smoke_table4_args("random,maxconddiv", tmp_path)
    assert main(args) == 0
    table = json.loads((tmp_path / "table4.json").read_text())
    rows = {(r["env"], r["method"]): r for r in table["rows"]}
    assert set(rows) == {("mountaincar", "random"), ("mountaincar", "maxconddiv")}
    assert rows["mountaincar", "maxconddiv"]["paper"] == 0.587
    assert rows["mountaincar", "random"]["dataset_frames"] == 300
    markdown = (tmp_path / "table4.md").read_text()
    assert "| mountaincar | cql | maxconddiv |" in markdown
    assert rows["mountaincar", "random"]["loss_function"] == "l2"
    assert "| 0 | l2 |" in markdown
    assert (tmp_path / "table4.csv").read_text().startswith("env,algo,method,mean")
    stamp = (tmp_path / "mountaincar" / "random-seed0" / "cql" / "metrics.json").stat()
    capsys.readouterr()
    assert main(args) == 0  # finished parts are read, not run again
    again = tmp_path / "mountaincar" / "random-seed0" / "cql" / "metrics.json"
    assert again.stat().st_mtime_ns == stamp.st_mtime_ns
    summary = args[: args.index("--seeds")] + ["--seeds", "0,1", "--frames", "300"]
    summary += ["--steps", "10", "--out", str(tmp_path), "--summarize"]
    assert main(summary) == 0  # seed 1 never ran: the rows of seed 0
    assert "| mountaincar | cql | random |" in capsys.readouterr().out
    assert json.loads((tmp_path / "table4.json").read_text())["finished_only"]
    assert again.stat().st_mtime_ns == stamp.st_mtime_ns


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["collect", "--env", "maze", "--frames", "0", "--out", "x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--frames" in err[0]
    code = main(
        ["online", "--env", "maze", "--algo", "sac", "--frames", "10"]
        + ["--out", str(tmp_path / "o")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "argument --algo" in err[0]
    assert KEYS[0] == "observation"


class TestOnlineSet:
    """``online --set KEY=VALUE``: any OnlineConfig field without a flag."""

    @staticmethod
    def _captured(monkeypatch):
        import torchrl_maxconddiv.offline.cli as offline_cli

        seen = []

        def fake(config, out):
            seen.append(config)
            return {
                "env": config.env,
                "algo": "sac",
                "score": 1.0,
                "random_score": 0.0,
                "budget": "b",
            }

        monkeypatch.setattr(offline_cli, "run_online", fake)
        return seen

    def test_fields_reach_the_config(self, tmp_path, monkeypatch, capsys):
        seen = self._captured(monkeypatch)
        args = ["online", "--env", "hopper", "--frames", "30000"]
        args += ["--out", str(tmp_path / "o"), "--set", "init_random_frames=25000"]
        args += ["--set", "hidden=64,32", "--set", "lr=1e-3"]
        assert main(args) == 0
        (config,) = seen
        assert config.init_random_frames == 25_000
        assert config.hidden == (64, 32) and config.lr == 1e-3
        assert config.frames == 30_000 and config.batch_size == 256
        assert main(args[:7]) == 0  # without --set: the command's default
        assert seen[1].init_random_frames == 5_000 and seen[1].hidden == (256, 256)

    @pytest.mark.parametrize(
        "pair, words",
        [
            ("foo=1", ["'foo'", "not an option", "init_random_frames"]),
            ("seed=3", ["use --seed"]),
            ("lr=abc", ["lr", "float"]),
            ("lr", ["KEY=VALUE"]),
            ("init_random_frames=-1", ["init_random_frames"]),
        ],
    )
    def test_a_bad_pair_is_one_line_naming_it(self, tmp_path, capsys, pair, words):
        args = ["online", "--env", "hopper", "--frames", "100"]
        code = main(args + ["--out", str(tmp_path / "o"), "--set", pair])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1, err
        assert all(w in err[0] for w in words), err[0]
        assert not (tmp_path / "o").exists()


class TestOnlineResume:
    @staticmethod
    def _config(env):
        return OnlineConfig(
            env=env,
            frames=300,
            init_random_frames=100,
            frames_per_batch=50,
            batch_size=16,
            hidden=(16,),
            eval_episodes=1,
            eval_every=150,
            checkpoint_every=50,
            eps_decay_frames=200,
        )

    @pytest.mark.parametrize("env", ["mountaincar", "hopper"])
    def test_interrupted_run_continues_bit_for_bit(self, tmp_path, env):
        """DQN (MountainCar) and SAC (Hopper): killed after 3 batches of 6,
        then run again, the same policy, scores and step counts as the
        uninterrupted run."""
        config = self._config(env)
        whole = run_online(config, tmp_path / "whole")
        part = tmp_path / "part"
        assert run_online(config, part, stop_after_batches=3) is None
        checkpoint = torch.load(part / "checkpoint.pt", weights_only=False)
        assert checkpoint["frames"] == 150 and checkpoint["updates"] == 50
        resumed = run_online(config, part)
        assert not (part / "checkpoint.pt").exists()
        for key in ("score", "best_score", "gradient_steps", "frames", "evaluations"):
            assert resumed[key] == whole[key], key
        a = torch.load(tmp_path / "whole" / "policy.pt", weights_only=False)["policy"]
        b = torch.load(part / "policy.pt", weights_only=False)["policy"]
        assert a.keys() == b.keys()
        for key in a.keys():
            assert torch.equal(a[key], b[key]), key

    def test_other_options_refused(self, tmp_path):
        config = self._config("mountaincar")
        assert run_online(config, tmp_path / "run", stop_after_batches=1) is None
        other = OnlineConfig(**{**config.__dict__, "lr": 1e-3})
        with pytest.raises(FileExistsError, match="other options"):
            run_online(other, tmp_path / "run")

    def test_damaged_checkpoint_is_named(self, tmp_path):
        config = self._config("mountaincar")
        assert run_online(config, tmp_path / "run", stop_after_batches=1) is None
        (tmp_path / "run" / "checkpoint.pt").write_bytes(b"not a checkpoint")
        with pytest.raises(RuntimeError, match="checkpoint.pt does not load"):
            run_online(config, tmp_path / "run")


def test_table4_runs_method_variants(tmp_path, capsys):
    args = smoke_table4_args("maxconddiv:split=newest", tmp_path)
    assert main(args) == 0
    folder = tmp_path / "mountaincar" / "maxconddiv+split=newest-seed0"
    meta = read_metadata(folder / "dataset")
    assert meta["method"] == "maxconddiv"
    assert meta["explorer_config"]["config"]["split"] == "newest"
    (row,) = json.loads((tmp_path / "table4.json").read_text())["rows"]
    assert row["method"] == "maxconddiv:split=newest" and row["paper"] is None
    assert "| mountaincar | cql | maxconddiv:split=newest |" in capsys.readouterr().out
    for bad, named in (("maxconddiv:nosuch=1", "'nosuch' is not an option"),
                       ("nomethod", "unknown method 'nomethod'"),
                       ("rnd,rnd", "names one twice")):  # fmt: skip
        bad_args = list(args)
        bad_args[bad_args.index("--methods") + 1] = bad
        assert main(bad_args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--methods" in err[0] and named in err[0], err


class TestOnlineSAC:
    """The online reference's SAC, against the soft Bellman backup and the
    actor objective written here in float64."""

    @staticmethod
    def _batch(gen, n, obs_dim, act_dim):
        terminated = torch.rand(n, 1, generator=gen) < 0.4
        terminated[0], terminated[1] = True, False
        return TensorDict(
            {
                "observation": torch.randn(n, obs_dim, generator=gen),
                "action": torch.rand(n, act_dim, generator=gen) * 2 - 1,
                ("next", "observation"): torch.randn(n, obs_dim, generator=gen),
                ("next", "reward"): torch.randn(n, 1, generator=gen),
                ("next", "done"): terminated.clone(),
                ("next", "terminated"): terminated,
            },
            [n],
        )

    @staticmethod
    def _q(loss, params, observation, action):
        """Q of each of the loss's two networks under ``params``, float64."""
        values = []
        for i in range(2):
            with params[i].to_module(loss.qvalue_network):
                td = TensorDict({"observation": observation, "action": action}, [])
                values.append(
                    loss.qvalue_network(td)["state_action_value"].squeeze(-1).double()
                )
        return torch.stack(values)

    @settings(max_examples=5, deadline=None)
    @given(seed=st.integers(0, 2**31 - 1))
    def test_q_target_and_actor_loss_are_the_soft_bellman_formulas(self, seed):
        """Target: r + gamma (1 - terminated) (min over the *target* nets of
        Q(s', a') - alpha log pi(a' | s')), a' drawn from the policy;
        actor loss: mean of alpha log pi(a | s) - min over the online nets of
        Q(s, a). The target nets are moved off the online ones first, so a
        loss that bootstrapped from the online nets, or past a termination,
        fails."""
        from torchrl_maxconddiv.envs import make_env
        from torchrl_maxconddiv.offline.online import _sac

        gen = torch.Generator().manual_seed(seed)
        torch.manual_seed(seed)
        config = OnlineConfig(env="hopper", hidden=(32, 32), gamma=0.97)
        env = make_env("hopper", maxconddiv=False, seed=None)
        actor, _, loss, _, _ = _sac(config, env)
        obs_dim = env.observation_spec["observation"].shape[-1]
        batch = self._batch(gen, 16, obs_dim, env.action_spec.shape[-1])
        with torch.no_grad():
            for p in loss.target_qvalue_network_params.values(True, True):
                p.add_(0.3 * torch.randn(p.shape, generator=gen))
            loss.log_alpha.fill_(float(torch.randn((), generator=gen)))
        online = loss.qvalue_network_params.flatten_keys()
        moved = loss.target_qvalue_network_params.flatten_keys()
        assert not any((online[k] == moved[k]).all() for k in online.keys())
        alpha = loss.log_alpha.detach().double().exp()

        torch.manual_seed(seed + 1)
        target = loss._compute_target_v2(batch.clone()).squeeze(-1).double()
        torch.manual_seed(seed + 1)
        with torch.no_grad():
            dist = actor.get_dist(batch["next"].clone())
            action = dist.rsample()
            log_prob = dist.log_prob(action).double()
            q = (
                self._q(
                    loss,
                    loss.target_qvalue_network_params,
                    batch["next", "observation"],
                    action,
                )
                .min(0)
                .values
            )
        alive = (~batch["next", "terminated"]).squeeze(-1).double()
        reward = batch["next", "reward"].squeeze(-1).double()
        expected = reward + 0.97 * alive * (q - alpha * log_prob)
        torch.testing.assert_close(target, expected, rtol=1e-5, atol=1e-5)

        torch.manual_seed(seed + 2)
        actor_loss, _ = loss.actor_loss(batch.clone())
        torch.manual_seed(seed + 2)
        with torch.no_grad():
            dist = actor.get_dist(batch.clone())
            action = dist.rsample()
            log_prob = dist.log_prob(action).double()
            q = (
                self._q(loss, loss.qvalue_network_params, batch["observation"], action)
                .min(0)
                .values
            )
        expected = (alpha * log_prob - q).mean()
        torch.testing.assert_close(
            actor_loss.mean().double(), expected, rtol=1e-5, atol=1e-5
        )

    @pytest.mark.parametrize("alpha", [None, 0.2])
    def test_a_fixed_alpha_stays_and_a_tuned_one_moves(self, alpha):
        from torchrl_maxconddiv.envs import make_env
        from torchrl_maxconddiv.offline.online import _sac

        gen = torch.Generator().manual_seed(int(torch.randint(2**31, ())))
        config = OnlineConfig(env="hopper", hidden=(16,), alpha=alpha)
        env = make_env("hopper", maxconddiv=False, seed=None)
        _, _, loss, terms, _ = _sac(config, env)
        optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
        obs_dim = env.observation_spec["observation"].shape[-1]
        for _ in range(3):
            batch = self._batch(gen, 32, obs_dim, env.action_spec.shape[-1])
            out = loss(batch)
            optimizer.zero_grad()
            sum(out[k] for k in terms).backward()
            optimizer.step()
        tuned = any(p is loss.log_alpha for p in loss.parameters())
        if alpha is None:
            assert tuned and loss._alpha.item() != 1.0
        else:
            assert not tuned and loss._alpha.item() == pytest.approx(0.2, rel=1e-6)

    def test_alpha_is_checked(self):
        with pytest.raises(ConfigError, match="alpha"):
            OnlineConfig(env="mountaincar", alpha=0.2).check()
        with pytest.raises(ConfigError, match="alpha"):
            OnlineConfig(env="hopper", alpha=0.0).check()


class TestTermination:
    """``terminate_when_unhealthy``: the explorers' env, the online
    reference's and every evaluation's, recorded in the dataset."""

    @staticmethod
    def _recording(monkeypatch, module):
        calls = []
        real = module.make_env

        def make_env(*args, **kwargs):
            calls.append(kwargs.get("terminate_when_unhealthy", False))
            return real(*args, **kwargs)

        monkeypatch.setattr(module, "make_env", make_env)
        return calls

    @pytest.mark.parametrize("terminate", [False, True])
    def test_the_online_reference_trains_and_scores_on_its_env(
        self, tmp_path, monkeypatch, terminate
    ):
        import torchrl_maxconddiv.offline.online as online
        import torchrl_maxconddiv.offline.run as run

        train_calls = self._recording(monkeypatch, online)
        eval_calls = self._recording(monkeypatch, run)
        config = TestOnlineResume._config("hopper")
        config.terminate_when_unhealthy = terminate
        metrics = run_online(config, tmp_path / "run")
        assert metrics["frames"] == 300
        assert train_calls == [terminate]
        assert eval_calls and set(eval_calls) == {terminate}

    def test_a_terminating_env_ends_the_random_walk_early(self):
        """What the option changes: the random policy's Hopper episodes end at
        the fall (well before the 1,000-step limit), so their returns differ."""
        import torchrl_maxconddiv.offline.run as run

        ended = run.evaluate_return(
            "hopper", None, 2, seed=3, terminate_when_unhealthy=True
        )
        full = run.evaluate_return("hopper", None, 2, seed=3)
        assert ended != full

    def test_the_offline_evaluation_reads_the_datasets_env(
        self, collected, tmp_path, monkeypatch
    ):
        import shutil

        import torchrl_maxconddiv.offline.run as run

        root, _, _ = collected
        dataset = tmp_path / "ds"
        shutil.copytree(root / "ds", dataset)
        meta_path = dataset / "metadata.json"
        meta = json.loads(meta_path.read_text())
        assert meta["terminate_when_unhealthy"] is False  # recorded by collect
        meta["terminate_when_unhealthy"] = True
        meta_path.write_text(json.dumps(meta))
        seen = []

        def evaluate_return(*args, terminate_when_unhealthy=False, **kwargs):
            seen.append(terminate_when_unhealthy)
            return [0.0]

        monkeypatch.setattr(run, "evaluate_return", evaluate_return)
        config = OfflineConfig(steps=4, eval_every=2, hidden=(8,), batch_size=8)
        run_offline(dataset, config, tmp_path / "cql")
        assert seen == [True, True]

    def test_options_without_health_are_refused(self):
        with pytest.raises(ConfigError) as info:
            OnlineConfig(env="maze", terminate_when_unhealthy=True).check()
        assert info.value.field == "terminate_when_unhealthy"

    def test_a_run_saved_before_the_option_resumes(self, tmp_path):
        config = TestOnlineResume._config("mountaincar")
        assert run_online(config, tmp_path / "run", stop_after_batches=1) is None
        _forget(tmp_path / "run", "terminate_when_unhealthy")
        assert run_online(config, tmp_path / "run")["frames"] == 300

    def test_a_finished_run_with_other_options_is_refused(self, tmp_path):
        config = TestOnlineResume._config("mountaincar")
        run_online(config, tmp_path / "run")
        other = OnlineConfig(**{**config.__dict__, "lr": 1e-3})
        with pytest.raises(FileExistsError, match="other options"):
            run_online(other, tmp_path / "run")

    def test_table4_refuses_a_dataset_of_the_other_env(self, collected, tmp_path):
        import shutil

        from torchrl_maxconddiv.offline.table4 import _check_env_options

        root, _, _ = collected
        _check_env_options(root / "ds", {})  # collected without termination
        with pytest.raises(FileExistsError, match="terminate_when_unhealthy"):
            _check_env_options(root / "ds", {"terminate_when_unhealthy": True})
        old = tmp_path / "old"
        shutil.copytree(root / "ds", old)
        meta = json.loads((old / "metadata.json").read_text())
        del meta["terminate_when_unhealthy"]  # written before the key
        (old / "metadata.json").write_text(json.dumps(meta))
        _check_env_options(old, {})


class TestLossFunction:
    """The TD loss: l2 by default (TorchRL's sota scripts), smooth_l1 on ask;
    runs saved before the option count as the loss that code used."""

    @pytest.mark.parametrize(
        "algo, spec",
        [
            ("cql", OneHot(2)),
            ("iql", OneHot(2)),
            ("cql", Bounded(-1.0, 1.0, shape=(2,))),
            ("iql", Bounded(-1.0, 1.0, shape=(2,))),
            ("td3bc", Bounded(-1.0, 1.0, shape=(2,))),
        ],
    )
    def test_every_offline_loss_follows_the_option(self, algo, spec):
        for name in ("l2", "smooth_l1"):
            options = {} if name == "l2" else {"loss_function": name}
            config = OfflineConfig(algo=algo, hidden=(8,), **options)
            learner = build_learner(config, 3, spec, torch.zeros(3), torch.ones(3))
            assert learner.loss.loss_function == name

    def test_the_online_reference_follows_the_option(self):
        from torchrl_maxconddiv.envs import make_env
        from torchrl_maxconddiv.offline.online import _dqn, _sac

        for env_name, build in (("hopper", _sac), ("mountaincar", _dqn)):
            env = make_env(env_name, seed=0, maxconddiv=False)
            for name in ("l2", "smooth_l1"):
                config = OnlineConfig(env=env_name, hidden=(8,), loss_function=name)
                loss = build(config, env)[2]
                assert loss.loss_function == name
            env.close()
        with pytest.raises(ConfigError, match="loss_function"):
            OnlineConfig(env="hopper", loss_function="l1").check()
        with pytest.raises(ConfigError, match="loss_function"):
            OfflineConfig(loss_function="huber").check()

    @pytest.mark.parametrize("algo, legacy", [("cql", "l2"), ("iql", "smooth_l1")])
    def test_an_offline_run_saved_before_the_option(
        self, collected, tmp_path, algo, legacy
    ):
        """MountainCar (discrete): old CQL used l2, old IQL smooth_l1; the
        other loss is refused, naming the field; the old one resumes."""
        root, _, _ = collected
        config = OfflineConfig(
            algo=algo, steps=4, eval_every=2, eval_episodes=1, hidden=(8,),
            batch_size=16, checkpoint_every=1,
        )  # fmt: skip
        out = tmp_path / "run"
        assert run_offline(root / "ds", config, out, stop_after_steps=2) is None
        _forget(out, "offline", "loss_function")
        other = "smooth_l1" if legacy == "l2" else "l2"
        with pytest.raises(FileExistsError, match=r"\(loss_function\)"):
            run_offline(root / "ds", OfflineConfig(**{**config.__dict__,
                        "loss_function": other}), out)  # fmt: skip
        kept = OfflineConfig(**{**config.__dict__, "loss_function": legacy})
        assert run_offline(root / "ds", kept, out)["steps"] == 4

    def test_a_finished_offline_run_with_other_options_is_refused(
        self, collected, tmp_path
    ):
        root, _, _ = collected
        config = OfflineConfig(
            steps=2, eval_every=2, eval_episodes=1, hidden=(8,), batch_size=16
        )
        first = run_offline(root / "ds", config, tmp_path / "run")
        assert run_offline(root / "ds", config, tmp_path / "run") == first
        other = OfflineConfig(**{**config.__dict__, "lr": 1e-3})
        with pytest.raises(FileExistsError, match=r"other options or data \(lr\)"):
            run_offline(root / "ds", other, tmp_path / "run")

    def test_an_online_run_saved_before_the_option(self, tmp_path):
        """Old MountainCar DQN runs used l2: they resume under the default."""
        config = TestOnlineResume._config("mountaincar")
        assert run_online(config, tmp_path / "run", stop_after_batches=1) is None
        _forget(tmp_path / "run", "loss_function")
        other = OnlineConfig(**{**config.__dict__, "loss_function": "smooth_l1"})
        with pytest.raises(FileExistsError, match="other options"):
            run_online(other, tmp_path / "run")
        assert run_online(config, tmp_path / "run")["frames"] == 300

    def test_table4_states_each_rows_loss(self, tmp_path, capsys):
        args = smoke_table4_args("random", tmp_path)
        args[args.index("--small") : args.index("--small")] = [
            "--algos", "cql,iql", "--loss-function", "smooth_l1",
        ]  # fmt: skip
        assert main(args) == 0
        online = json.loads(
            (tmp_path / "mountaincar" / "online" / "config.json").read_text()
        )
        assert online["loss_function"] == "smooth_l1"
        rows = json.loads((tmp_path / "table4.json").read_text())["rows"]
        assert [r["loss_function"] for r in rows] == ["smooth_l1", "smooth_l1"]
        # a run saved before the option: the loss its code used (discrete
        # CQL l2, IQL smooth_l1)
        for algo in ("cql", "iql"):
            _forget(
                tmp_path / "mountaincar" / "random-seed0" / algo,
                "offline",
                "loss_function",
            )
        capsys.readouterr()
        assert main([*args, "--summarize"]) == 0
        rows = json.loads((tmp_path / "table4.json").read_text())["rows"]
        assert [r["loss_function"] for r in rows] == ["l2", "smooth_l1"]
        assert "| 0 | l2 |" in capsys.readouterr().out

    @pytest.mark.parametrize(
        "command",
        [
            ["offline", "--dataset", "d", "--steps", "3", "--out", "o"],
            ["online", "--env", "hopper", "--frames", "9", "--out", "o"],
            ["table4", "--envs", "hopper", "--methods", "random"]
            + ["--frames", "9", "--steps", "3", "--out", "o"],
        ],
        ids=lambda c: c[0],
    )
    def test_every_command_takes_the_loss_function(self, command, capsys):
        from torchrl_maxconddiv.cli import _parser

        parser = _parser()
        assert parser.parse_args(command).loss_function == "l2"
        chosen = [*command, "--loss-function", "smooth_l1"]
        assert parser.parse_args(chosen).loss_function == "smooth_l1"
        capsys.readouterr()
        assert main([*command, "--loss-function", "huber"]) == 2
        assert "--loss-function: invalid choice: 'huber'" in capsys.readouterr().err


def test_a_moved_offline_run_resumes_and_other_data_is_refused(collected, tmp_path):
    """The dataset is known by its files' hashes: a run folder moved with a
    copy of its dataset resumes to the same scores; other data is refused."""
    import shutil

    root, _, _ = collected
    config = OfflineConfig(
        steps=6, eval_every=3, eval_episodes=1, hidden=(8,), batch_size=16,
        checkpoint_every=1,
    )  # fmt: skip
    whole = run_offline(root / "ds", config, tmp_path / "whole")
    assert run_offline(root / "ds", config, tmp_path / "a", stop_after_steps=4) is None
    shutil.copytree(root / "ds", tmp_path / "copy")
    shutil.move(tmp_path / "a", tmp_path / "b")
    moved = run_offline(tmp_path / "copy", config, tmp_path / "b")
    assert moved["score"] == whole["score"] and moved["steps"] == 6
    other = tmp_path / "other"
    collect("mountaincar", "maxconddiv", 300, other, options=OPTIONS)
    with pytest.raises(FileExistsError, match=r"\(dataset_files\)"):
        run_offline(other, config, tmp_path / "b")
