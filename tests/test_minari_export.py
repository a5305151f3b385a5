"""The Minari export of exploration datasets: read back by Minari and TorchRL."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_maxconddiv.cli import main
from torchrl_maxconddiv.offline import DatasetError, collect, write_dataset
from torchrl_maxconddiv.offline.minari_export import export_minari

minari = pytest.importorskip("minari")


def _hand_rows(lengths, obs_dim=12, act_dim=3, seed=0):
    """Episodes of ``lengths`` (the last partial, the others truncated), with
    their rows interleaved two episodes at a time (as sub-envs' rows come),
    each episode's rows in time order."""
    gen = torch.Generator().manual_seed(seed)
    parts = []
    for episode, n in enumerate(lengths):
        obs = torch.randn(n + 1, obs_dim, generator=gen)
        truncated = torch.zeros(n, 1, dtype=torch.bool)
        terminated = torch.zeros(n, 1, dtype=torch.bool)
        if episode == 1:
            terminated[-1] = True
        elif episode < len(lengths) - 1:
            truncated[-1] = True
        parts.append(
            TensorDict(
                {
                    "observation": obs[:-1],
                    "action": torch.rand(n, act_dim, generator=gen) * 2 - 1,
                    "episode": torch.full((n,), episode),
                    "step": torch.arange(n),
                    "next": {
                        "observation": obs[1:],
                        "reward": torch.randn(n, 1, generator=gen),
                        "terminated": terminated,
                        "truncated": truncated,
                        "done": terminated | truncated,
                    },
                },
                [n],
            )
        )
    rows = torch.cat(parts)
    # interleave: a fixed permutation that keeps each episode's time order
    key = torch.cat(
        [torch.arange(p.shape[0]) * 2 + (i % 2) for i, p in enumerate(parts)]
    )
    return rows[torch.sort(key, stable=True).indices], parts


@pytest.fixture
def minari_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


class TestExport:
    def test_episodes_bit_for_bit(self, tmp_path, minari_root):
        rows, parts = _hand_rows([6, 4, 9, 3])
        write_dataset(
            tmp_path / "ds", rows, {"env": "hopper", "method": "icm", "seed": 2}
        )
        folder = export_minari(tmp_path / "ds", minari_root)
        assert folder == minari_root / "hopper-icm-seed2-v0"
        assert [p.name for p in minari_root.iterdir()] == ["hopper-icm-seed2-v0"]
        dataset = minari.load_dataset("hopper-icm-seed2-v0")
        assert (dataset.total_episodes, dataset.total_steps) == (4, 22)
        for ep, part in zip(dataset.iterate_episodes(), parts, strict=True):
            obs = torch.cat([part["observation"], part["next", "observation"][-1:]])
            np.testing.assert_array_equal(ep.observations, obs.numpy())
            np.testing.assert_array_equal(ep.actions, part["action"].numpy())
            for mine, key in [
                (ep.rewards, "reward"),
                (ep.terminations, "terminated"),
                (ep.truncations, "truncated"),
            ]:
                expected = part["next", key].reshape(-1).numpy()
                assert mine.dtype == expected.dtype, key
                np.testing.assert_array_equal(mine, expected)
            assert ep.observations.dtype == np.float32
        meta = json.loads(dataset.storage.metadata["maxconddiv"])
        assert (meta["env"], meta["method"], meta["seed"]) == ("hopper", "icm", 2)
        assert meta["transitions"] == 22
        box = dataset.action_space
        assert box.shape == (3,) and (box.low == -1).all() and (box.high == 1).all()

    def test_a_collection_with_discrete_actions(self, tmp_path, minari_root):
        """A MountainCar collection: actions as indices, episodes as collected.
        (Read back with Minari's reader: TorchRL 0.15's MinariExperienceReplay
        with load_from_local_minari=True returns zeros, its memmap_like
        copies no data; docs/offline.md.)"""
        from torchrl_maxconddiv.offline import load_transitions

        options = dict(num_envs=1, frames_per_batch=100, progress_every=0)
        options.update(eval_steps=20, checkpoint_eval_steps=0, checkpoint_every=300)
        collect("mountaincar", "random", 600, tmp_path / "ds", options=options)
        ours = load_transitions(tmp_path / "ds")
        export_minari(tmp_path / "ds", minari_root, dataset_id="mc-test-v1")
        dataset = minari.load_dataset("mc-test-v1")
        assert dataset.action_space.n == 3 and dataset.total_steps == 600
        episodes = list(dataset.iterate_episodes())
        assert [len(ep.actions) for ep in episodes] == [500, 100]
        actions = np.concatenate([ep.actions for ep in episodes])
        np.testing.assert_array_equal(actions, ours["action"].argmax(-1).numpy())
        assert not (ours["action"].sum(-1) != 1).any()  # one-hot, as collected
        obs = np.concatenate([ep.observations[:-1] for ep in episodes])
        np.testing.assert_array_equal(obs, ours["observation"].numpy())
        last = np.stack([ep.observations[-1] for ep in episodes])
        ends = [499, 599]
        np.testing.assert_array_equal(last, ours["next", "observation"][ends].numpy())
        truncations = np.concatenate([ep.truncations for ep in episodes])
        assert truncations.nonzero()[0].tolist() == [499]  # the partial one: none
        rewards = np.concatenate([ep.rewards for ep in episodes])
        np.testing.assert_array_equal(rewards, ours["next", "reward"].reshape(-1))


class TestErrors:
    def test_broken_trajectory_names_the_episode(self, tmp_path, minari_root):
        rows, _ = _hand_rows([5, 5])
        first = (rows["episode"] == 1).nonzero()[2, 0]
        rows["next", "observation"][first] += 1.0
        write_dataset(tmp_path / "ds", rows, {"env": "hopper", "method": "x"})
        with pytest.raises(DatasetError, match="^episode 1: a next observation"):
            export_minari(tmp_path / "ds", minari_root)
        assert not minari_root.exists() or not any(minari_root.iterdir())

    def test_existing_target_and_failed_write_leave_nothing_half(
        self, tmp_path, minari_root, monkeypatch
    ):
        rows, _ = _hand_rows([4, 3])
        write_dataset(tmp_path / "ds", rows, {"env": "hopper", "method": "x"})
        export_minari(tmp_path / "ds", minari_root)
        with pytest.raises(FileExistsError, match="hopper-x-seed0-v0"):
            export_minari(tmp_path / "ds", minari_root)
        import minari.utils

        def broken(*args, **kwargs):
            raise OSError("disk full")

        monkeypatch.setattr(minari.utils, "create_dataset_from_buffers", broken)
        with pytest.raises(OSError, match="disk full"):
            export_minari(tmp_path / "ds", minari_root, dataset_id="other-v0")
        assert sorted(p.name for p in minari_root.iterdir()) == ["hopper-x-seed0-v0"]

    def test_cli_writes_and_errors_in_one_line(self, tmp_path, minari_root, capsys):
        rows, _ = _hand_rows([4, 3])
        write_dataset(tmp_path / "ds", rows, {"env": "hopper", "method": "x"})
        args = ["export-minari", "--dataset", str(tmp_path / "ds")]
        assert main([*args, "--root", str(minari_root)]) == 0
        assert "hopper-x-seed0-v0" in capsys.readouterr().out
        assert main([*args, "--root", str(minari_root)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("maxconddiv export-minari: error:") and "\n" not in err
        missing = ["export-minari", "--dataset", str(tmp_path / "nope")]
        assert main([*missing, "--root", str(minari_root)]) == 2
        err = capsys.readouterr().err.strip()
        assert "no such folder" in err and "\n" not in err
