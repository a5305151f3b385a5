"""The thought experiment (Section 4.1): policies, scores, metrics, command line."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest
import torch

from torchrl_maxconddiv import ccsd, joint_csd
from torchrl_maxconddiv.experiments import thought_experiment as te

F64 = torch.float64


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """These runs use many tiny tensor ops: on a busy 2-core box, two intra-op
    threads make them ~30x slower (measured: 0.6 s vs 28 s for one test)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _unit(degrees):
    rad = torch.tensor(degrees, dtype=F64) * math.pi / 180
    return torch.stack([rad.cos(), rad.sin()], dim=-1)


def _path(headings_deg, start=(100.0, 100.0)):
    """States and unit moves of a path with the given headings."""
    moves = _unit(headings_deg)
    origin = torch.tensor([start], dtype=F64)
    return torch.cat([origin, origin + moves.cumsum(0)]), moves


# Two hand-made paths of 12 moves (an L, then a zigzag off the lattice).
HEADINGS = [
    [0, 0, 0, 0, 90, 90, 90, 90, 37, 37, 200, 200],
    [10, 250, 10, 250, 10, 123, 123, 123, 123, 300, 300, 45],
]
CANDIDATES = [3.0, 51.0, 97.0, 166.0, 181.0, 250.0, 333.0]


def _brute_force_scores(states, moves, candidates, divergence, window, split):
    """One estimator call per candidate, on a window built transition by transition."""
    past = [
        (torch.cat([states[i], moves[i]]), states[i + 1]) for i in range(len(moves))
    ]
    s_t = states[-1]
    scores = []
    for a in candidates:
        last = [*past, (torch.cat([s_t, a]), s_t + a)][-window:]
        n = len(last)
        if n < 2:
            scores.append(0.0)
            continue
        x = torch.stack([xy[0] for xy in last])
        y = torch.stack([xy[1] for xy in last])
        if split == "halves":
            xf, yf, xc, yc = x[: n // 2], y[: n // 2], x[n // 2 :], y[n // 2 :]
        elif split == "overlap":  # the earlier ones against all of them
            xf, yf, xc, yc = x[:-1], y[:-1], x, y
        else:  # "newest" / "last": the earlier ones against the candidate
            xf, yf, xc, yc = x[:-1], y[:-1], x[-1:], y[-1:]
        value = divergence(xf, yf, xc, yc, sigma=1.0)
        scores.append(value.item())
    return torch.tensor(scores, dtype=F64)


class TestWindowScores:
    @pytest.mark.parametrize("split", te.SPLITS)
    @pytest.mark.parametrize("divergence", [ccsd, joint_csd])
    @pytest.mark.parametrize(("t", "window"), [(12, 8), (12, 50), (3, 50), (1, 50)])
    def test_batched_scores_match_one_call_per_candidate(
        self, divergence, split, t, window
    ):
        paths = [_path(h[:t]) for h in HEADINGS]
        states = torch.stack([p[0] for p in paths])
        moves = torch.stack([p[1] for p in paths])
        cands = _unit(CANDIDATES).expand(2, -1, -1)
        batched = te.window_scores(
            states, moves, cands, divergence, sigma=1.0, window=window, split=split
        )
        for trial in range(2):
            expected = _brute_force_scores(
                states[trial], moves[trial], cands[trial], divergence, window, split
            )
            torch.testing.assert_close(batched[trial], expected, rtol=1e-10, atol=1e-10)

    @pytest.mark.parametrize("split", te.SPLITS)
    @pytest.mark.parametrize("divergence", [ccsd, joint_csd])
    def test_greedy_choice_is_the_brute_force_argmax(self, divergence, split):
        paths = [_path(h) for h in HEADINGS]
        states = torch.stack([p[0] for p in paths])
        moves = torch.stack([p[1] for p in paths])
        cands = _unit(CANDIDATES).expand(2, -1, -1)
        scores = te.window_scores(
            states, moves, cands, divergence, window=8, split=split
        )
        chosen = te.greedy_choice(scores, torch.Generator().manual_seed(0))
        for trial in range(2):
            brute = _brute_force_scores(
                states[trial], moves[trial], cands[trial], divergence, 8, split
            )
            top2 = brute.topk(2).values
            assert top2[0] - top2[1] > 1e-6, "hand-made case must have a unique max"
            assert chosen[trial].item() == brute.argmax().item()

    def test_first_step_scores_zero(self):
        states = torch.tensor([[[100.0, 100.0]]], dtype=F64)
        moves = torch.zeros(1, 0, 2, dtype=F64)
        scores = te.window_scores(states, moves, _unit(CANDIDATES)[None], ccsd)
        assert torch.equal(scores, torch.zeros(1, len(CANDIDATES), dtype=F64))


class TestWhyTheSplitMatters:
    """On a straight line with a full window, what does each greedy step prefer?

    These back the explanation in docs/thought_experiment.md.
    """

    def _line_scores(self, divergence, split):
        states, moves = _path([0.0] * 60)
        ahead_side_back = _unit([0.0, 90.0, 180.0])[None]
        return te.window_scores(
            states[None], moves[None], ahead_side_back, divergence, split=split
        )[0]

    def test_ccsd_halves_prefers_turning_back(self):
        ahead, side, back = self._line_scores(ccsd, "halves").tolist()
        assert back > side > ahead

    def test_ccsd_last_prefers_carrying_on(self):
        ahead, side, back = self._line_scores(ccsd, "last").tolist()
        assert ahead > side > back

    def test_joint_halves_prefers_carrying_on(self):
        ahead, side, back = self._line_scores(joint_csd, "halves").tolist()
        assert ahead > side > back

    def test_joint_last_prefers_turning_back(self):
        ahead, side, back = self._line_scores(joint_csd, "last").tolist()
        assert back > side > ahead


class TestEntropyScores:
    def test_matches_counter_entropy(self):
        states, _ = _path(HEADINGS[1])
        cands = _unit(CANDIDATES)
        scores = te.entropy_scores(states[None], cands[None])[0]
        for k, a in enumerate(cands):
            cells = [tuple(np.round(p).astype(int)) for p in states.numpy()]
            cells.append(tuple(np.round((states[-1] + a).numpy()).astype(int)))
            counts = np.array(list(Counter(cells).values()), dtype=float)
            p = counts / counts.sum()
            assert scores[k].item() == pytest.approx(-(p * np.log(p)).sum(), abs=1e-12)

    def test_a_new_cell_beats_a_visited_one(self):
        states, _ = _path([0.0, 0.0])  # cells (100,100), (101,100), (102,100)
        back_ahead = _unit([180.0, 0.0])[None]
        back, ahead = te.entropy_scores(states[None], back_ahead)[0].tolist()
        assert ahead == pytest.approx(math.log(4)) and back < ahead


class TestKdeEntropyScores:
    @pytest.mark.parametrize("sigma", [0.5, 1.0, 3.0])
    def test_matches_a_double_loop(self, sigma):
        states, _ = _path(HEADINGS[0])
        cands = _unit(CANDIDATES)
        scores = te.kde_entropy_scores(states[None], cands[None], sigma=sigma)[0]
        for k, a in enumerate(cands):
            pts = torch.cat([states, (states[-1] + a)[None]]).tolist()
            total = sum(
                math.exp(-((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2) / (2 * sigma**2))
                for p in pts
                for q in pts
            )
            expected = -math.log(total / len(pts) ** 2)
            assert scores[k].item() == pytest.approx(expected, rel=1e-12)


class TestGreedyChoice:
    def test_ties_are_broken_at_random_among_the_tied_only(self):
        scores = torch.tensor([[1.0, 3.0, 3.0, 2.0, 3.0 - 1e-12]], dtype=F64)
        g = torch.Generator().manual_seed(0)
        picks = Counter(te.greedy_choice(scores, g).item() for _ in range(300))
        assert set(picks) == {1, 2, 4}
        assert min(picks.values()) > 60  # each about 100 of 300

    def test_candidate_directions_are_unit_evenly_spaced_and_rotated(self):
        d = te.candidate_directions(50, 16, torch.Generator().manual_seed(0))
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(50, 16, dtype=F64))
        angles = torch.atan2(d[..., 1], d[..., 0])
        gaps = angles.diff(dim=-1) % (2 * math.pi)
        torch.testing.assert_close(gaps, torch.full_like(gaps, 2 * math.pi / 16))
        offsets = angles[:, 0] % (2 * math.pi / 16)
        assert offsets.std() > 0.05  # not one lattice


class TestSimulate:
    @pytest.mark.parametrize("policy", te.ALL_POLICIES)
    def test_unit_steps_from_the_start(self, policy):
        traj = te.simulate(policy, 4, 40, torch.Generator().manual_seed(1))
        assert traj.shape == (4, 41, 2)
        np.testing.assert_array_equal(traj[:, 0], np.broadcast_to(te.START, (4, 2)))
        np.testing.assert_allclose(
            np.linalg.norm(np.diff(traj, axis=1), axis=-1), 1.0, atol=1e-9
        )

    def test_random_walk_spreads_like_sqrt_steps(self):
        steps = 400
        traj = te.simulate("random", 400, steps, torch.Generator().manual_seed(2))
        final = np.linalg.norm(traj[:, -1] - traj[:, 0], axis=-1)
        # E|S|^2 = steps exactly; E|S| = sqrt(pi steps / 4) = 17.7 (Rayleigh). Both
        # sample means are within ~5% here; the bounds allow 25%.
        assert 0.75 * steps < (final**2).mean() < 1.25 * steps
        assert 0.75 < final.mean() / math.sqrt(math.pi * steps / 4) < 1.25

    def test_maxconddiv_last_split_is_radial_and_random_is_not(self):
        r = te.run_thought_experiment(
            ["random", "maxconddiv"], trials=10, steps=60, split="last"
        )
        random_r = r["metrics"]["random"]["radialness_mean"]
        cond_r = r["metrics"]["maxconddiv"]["radialness_mean"]
        # Random: about sqrt(pi / 240) = 0.11. A greedy choice replaced by a
        # random one would be as low; the paper's fireworks are near 1.
        assert random_r < 0.3
        assert cond_r > 0.8 and cond_r > 3 * random_r

    def test_maxjdiv_halves_is_radial_and_maxconddiv_halves_is_not(self):
        r = te.run_thought_experiment(["maxjdiv", "maxconddiv"], trials=10, steps=60)
        assert r["metrics"]["maxjdiv"]["radialness_mean"] > 0.8
        assert r["metrics"]["maxconddiv"]["radialness_mean"] < 0.4


class TestRunThoughtExperiment:
    def test_deterministic_under_a_seed(self):
        kw = {"trials": 3, "steps": 30, "seed": 5}
        a, b = te.run_thought_experiment(**kw), te.run_thought_experiment(**kw)
        c = te.run_thought_experiment(**{**kw, "seed": 6})
        for policy in te.POLICIES:
            np.testing.assert_array_equal(
                a["trajectories"][policy], b["trajectories"][policy]
            )
            assert a["metrics"][policy] == b["metrics"][policy]
            assert not np.array_equal(
                a["trajectories"][policy], c["trajectories"][policy]
            )

    def test_a_subset_of_policies_reproduces_the_full_run(self):
        full = te.run_thought_experiment(trials=2, steps=20, seed=3)
        one = te.run_thought_experiment(["maxconddiv"], trials=2, steps=20, seed=3)
        np.testing.assert_array_equal(
            one["trajectories"]["maxconddiv"], full["trajectories"]["maxconddiv"]
        )

    def test_metrics_of_a_straight_line_and_of_a_return(self):
        out_and_back = _path([0.0] * 5 + [180.0] * 5)[0].numpy()[None]
        m = te.trajectory_metrics(out_and_back)
        assert m["final_distance_mean"] == pytest.approx(0.0, abs=1e-12)
        assert m["max_distance_mean"] == pytest.approx(5.0)
        assert m["cells_visited_mean"] == 6.0
        assert m["turn_median_deg"] == pytest.approx(0.0)  # 8 of 9 turns are 0
        line = _path([45.0] * 10)[0].numpy()[None]
        assert te.trajectory_metrics(line)["radialness_mean"] == pytest.approx(1.0)
        zigzag = _path([0.0, 180.0] * 5)[0].numpy()[None]
        assert te.trajectory_metrics(zigzag)["turn_median_deg"] == pytest.approx(180.0)

    @pytest.mark.parametrize(
        ("kwargs", "match"),
        [
            ({"trials": 0}, "trials must be >= 1"),
            ({"steps": 0}, "steps must be >= 1"),
            ({"seed": -1}, "seed must be >= 0"),
            ({"policies": ["random", "maxfoo"]}, "unknown policy 'maxfoo'"),
            ({"policies": []}, "at least one"),
            ({"policies": ["random", "random"]}, "must not repeat"),
            ({"n_directions": 1}, "n_directions must be >= 2"),
            ({"sigma": 0.0}, "sigma must be finite and > 0"),
            ({"window": 1}, "window must be >= 2"),
            ({"split": "thirds"}, "split must be one of"),
        ],
    )
    def test_bad_arguments(self, kwargs, match):
        with pytest.raises(ValueError, match=match):
            te.run_thought_experiment(**kwargs)

    def test_non_integer_trials(self):
        with pytest.raises(TypeError, match="trials must be an integer"):
            te.run_thought_experiment(trials=2.5)


class TestMain:
    ARGS = ["--trials", "2", "--steps", "12"]

    def test_writes_the_files(self, tmp_path, capsys):
        out = tmp_path / "run"
        assert te.main([*self.ARGS, "--out", str(out)]) == 0
        assert sorted(p.name for p in out.iterdir()) == sorted(te._FILES)
        metrics = json.loads((out / "metrics.json").read_text())
        assert list(metrics) == list(te.POLICIES)
        for m in metrics.values():
            assert {
                "final_distance_mean",
                "final_distance_std",
                "max_distance_mean",
                "radialness_mean",
            } <= set(m)
        config = json.loads((out / "config.json").read_text())
        assert config["trials"] == 2 and config["steps"] == 12
        assert config["sigma"] == 1.0 and config["window"] == 50
        assert (out / "fireworks.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert [p.name for p in tmp_path.iterdir()] == ["run"]  # no partial left
        assert "wrote" in capsys.readouterr().out

    def test_rerun_into_an_existing_folder_replaces_the_files(self, tmp_path):
        out = tmp_path / "run"
        out.mkdir()
        (out / "notes.txt").write_text("kept")
        args = ["--trials", "1", "--steps", "5", "--policies", "random", "--out"]
        assert te.main([*args, str(out), "--threads", "2"]) == 0
        assert torch.get_num_threads() == 1  # restored
        metrics = json.loads((out / "metrics.json").read_text())
        assert list(metrics) == ["random"]
        assert (out / "notes.txt").read_text() == "kept"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]

    @pytest.mark.parametrize(
        ("extra", "message"),
        [
            (["--trials", "0"], "trials must be >= 1"),
            (["--policies", "random", "maxfoo"], "unknown policy 'maxfoo'"),
            (["--split", "thirds"], "split must be one of"),
            (["--sigma", "-1"], "sigma must be finite and > 0"),
            (["--threads", "0"], "--threads must be >= 1"),
        ],
    )
    def test_bad_arguments_exit_2(self, tmp_path, capsys, extra, message):
        out = tmp_path / "run"
        assert te.main([*self.ARGS, *extra, "--out", str(out)]) == 2
        assert message in capsys.readouterr().err
        assert not out.exists() and not list(tmp_path.iterdir())

    def test_unwritable_out_exits_2(self, tmp_path, capsys):
        blocker = tmp_path / "a_file"
        blocker.write_text("")
        assert te.main([*self.ARGS, "--out", str(blocker / "run")]) == 2
        assert "not writable" in capsys.readouterr().err
        assert te.main([*self.ARGS, "--out", str(blocker)]) == 2
        assert "is not a folder" in capsys.readouterr().err

    def test_argparse_errors_return_2(self, capsys):
        assert te.main(["--trials", "many", "--out", "x"]) == 2
        assert te.main([]) == 2  # --out is required
        assert "--out" in capsys.readouterr().err

    def test_usage_line_names_the_command_it_was_called_as(self, capsys):
        assert te.main(["--help"], prog="maxconddiv thought-experiment") == 0
        assert capsys.readouterr().out.startswith(
            "usage: maxconddiv thought-experiment "
        )
        assert te.main(["--help"]) == 0
        assert capsys.readouterr().out.startswith(
            "usage: python -m torchrl_maxconddiv.experiments.thought_experiment"
        )
