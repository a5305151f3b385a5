"""The ``maxconddiv`` command line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_maxconddiv.cli import main
from torchrl_maxconddiv.envs import make_env
from torchrl_maxconddiv.evaluation import evaluate_episodes
from torchrl_maxconddiv.trainers import RunFolder, evaluate_run
from torchrl_maxconddiv.trainers.run_folder import CHECKPOINT_VERSION, load_episodes

# A tiny MountainCar run: 200 frames, 2 envs, a 100-step evaluation.
TINY = [
    "--env",
    "mountaincar",
    "--frames",
    "200",
    "--envs",
    "2",
    "--eval-steps",
    "100",
    "--set",
    "init_random_frames=100",
    "--set",
    "checkpoint_eval_steps=0",
    "--set",
    "hidden=8",
    "--quiet",
]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "run"
    # checkpoints at 100 and 200
    assert main(["train", *TINY, "--checkpoint-every", "100", "--out", str(out)]) == 0
    return out


def saved_states(folder: Path) -> np.ndarray:
    return np.concatenate(load_episodes(folder / "evaluation_states.npz"))


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize(
    "command", [[], ["train"], ["evaluate"], ["plot"], ["thought-experiment"]]
)
def test_help(command, capsys):
    assert main([*command, "--help"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(" ".join(["usage:", "maxconddiv", *command[:1]]) + " ")
    if command == ["train"]:
        for option in ("--env", "--method", "--frames", "--envs", "--seed", "--out"):
            assert option in out
        assert "--resume" in out


class TestErrors:
    @pytest.mark.parametrize(
        ("argv", "named"),
        [
            (["train", "--env", "pong"], "--env"),
            (["train", "--method", "maxent"], "--method"),
            (["train", "--frames", "0"], "--frames"),
            (["train", "--frames", "-5"], "--frames"),
            (["train", "--frames", "many"], "--frames"),
            (["train", "--envs", "0"], "--envs"),
            (["train", "--seed", "-1"], "--seed"),
            (["train", "--set", "lr"], "--set"),
            (["train", "--set", "nope=1"], "--set"),
            (["train", "--set", "lr=fast"], "--set lr"),
            (["train", "--set", "gamma=1.5"], "--set gamma"),
            (["train", "--set", "frames=3"], "--set"),
            (["train", "--env", "hopper", "--set", "hidden=0"], "--set hidden"),
            (["train", "--set", "hidden=8,x"], "--set hidden"),
            (["train", "--set", "activation=sigmoid"], "--set activation"),
            (["train", "--set", "rounding=maybe"], "--set rounding"),
            (["train", "--set", "tau=0"], "--set tau"),
            (["train", "--method", "re3", "--set", "knn_k=0"], "--set knn_k"),
            (
                ["train", "--method", "rise", "--set", "rise_alpha=1"],
                "--set rise_alpha",
            ),
            (["train", "--method", "icm", "--set", "icm_beta=1.5"], "--set icm_beta"),
            (["train", "--method", "random", "--set", "gamma=0.5"], "--set"),
            (["nonsense"], "COMMAND"),
            (["plot"], "RUN"),
        ],
    )
    def test_bad_argument_exits_2_naming_it(self, argv, named, capsys, tmp_path):
        code = main(
            [*argv, "--out", str(tmp_path / "x")] if argv[0] == "train" else argv
        )
        assert code == 2
        line = one_error_line(capsys)
        assert "error" in line and named in line, line
        assert not (tmp_path / "x").exists()

    def test_unwritable_out(self, tmp_path, capsys):
        blocker = tmp_path / "file"
        blocker.write_text("not a folder")
        assert main(["train", *TINY, "--out", str(blocker / "run")]) == 2
        line = one_error_line(capsys)
        assert "--out" in line and "not writable" in line

    def test_out_is_a_file(self, tmp_path, capsys):
        blocker = tmp_path / "file"
        blocker.write_text("not a folder")
        assert main(["train", *TINY, "--out", str(blocker)]) == 2
        assert "--out" in one_error_line(capsys)

    def test_resume_without_checkpoint(self, tmp_path, capsys):
        assert main(["train", "--out", str(tmp_path / "none"), "--resume"]) == 2
        line = one_error_line(capsys)
        assert "--resume" in line and "no run to resume" in line
        (tmp_path / "half").mkdir()
        (tmp_path / "half" / "config.json").write_text(
            json.dumps(
                {"algorithm": "dqn", "method": "maxconddiv", "config": {"frames": 10}}
            )
        )
        assert main(["train", "--out", str(tmp_path / "half"), "--resume"]) == 2
        assert "no checkpoint" in one_error_line(capsys)

    def test_finished_run_is_not_overwritten(self, tiny_run, capsys):
        metrics = (tiny_run / "metrics.json").read_text()
        assert main(["train", *TINY, "--out", str(tiny_run)]) == 2
        assert "finished" in one_error_line(capsys)
        assert main(["train", "--out", str(tiny_run), "--resume"]) == 2
        assert "finished" in one_error_line(capsys)
        assert (tiny_run / "metrics.json").read_text() == metrics

    def test_non_empty_folder(self, tmp_path, capsys):
        (tmp_path / "notes.txt").write_text("mine")
        assert main(["train", *TINY, "--out", str(tmp_path)]) == 2
        assert "not empty" in one_error_line(capsys)

    def test_evaluate_errors(self, tmp_path, tiny_run, capsys):
        assert main(["evaluate", str(tmp_path)]) == 2
        assert "RUN" in one_error_line(capsys)
        missing = tmp_path / "nope.pt"
        assert main(["evaluate", str(tiny_run), "--checkpoint", str(missing)]) == 2
        assert "--checkpoint" in one_error_line(capsys)
        assert main(["evaluate", str(tiny_run), "--eval-steps", "0"]) == 2
        assert "--eval-steps" in one_error_line(capsys)

    def test_checkpoint_of_another_version(self, tiny_run, tmp_path, capsys):
        """A checkpoint of another layout version: exit 2, one line naming the
        argument that points at it and the version (not a traceback)."""
        run = tmp_path / "run"
        shutil.copytree(tiny_run, run)
        (run / "metrics.json").unlink()  # an unfinished run, to resume
        latest = RunFolder(run).latest_checkpoint()
        state = torch.load(latest, weights_only=False)
        state["version"] = CHECKPOINT_VERSION + 1
        torch.save(state, latest)
        version = f"version {CHECKPOINT_VERSION + 1} checkpoint"
        assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 2
        line = one_error_line(capsys)
        assert "--resume" in line and version in line, line
        assert main(["evaluate", str(run), "--eval-steps", "5"]) == 2
        line = one_error_line(capsys)
        assert "argument RUN" in line and version in line, line
        argv = ["evaluate", str(tiny_run), "--checkpoint", str(latest)]
        assert main([*argv, "--eval-steps", "5", "--out", str(tmp_path / "e")]) == 2
        line = one_error_line(capsys)
        assert "--checkpoint" in line and version in line, line
        assert not (run / "metrics.json").exists()

    def test_damaged_checkpoints(self, tiny_run, tmp_path, capsys):
        """The newest checkpoint truncated: one warning line naming it, and the
        run resumes from the one before; none loads: one error line, exit 2."""
        ref, run = tiny_run, tmp_path / "run"
        shutil.copytree(ref, run)
        (run / "metrics.json").unlink()
        older, newest = RunFolder(run).checkpoint_paths()
        newest.write_bytes(newest.read_bytes()[:1000])
        capsys.readouterr()
        assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 0
        line = one_error_line(capsys)
        assert line.startswith("maxconddiv: warning: skipping unreadable checkpoint")
        assert str(newest) in line, line
        timing = {"train_seconds", "eval_seconds", "frames_per_second"}
        got, expected = (
            {k: v for k, v in json.loads((r / "metrics.json").read_text()).items()}
            for r in (run, ref)
        )
        assert {k: v for k, v in got.items() if k not in timing} == {
            k: v for k, v in expected.items() if k not in timing
        }
        (run / "metrics.json").unlink()
        for path in RunFolder(run).checkpoint_paths():
            path.write_bytes(b"garbage" * 100)
        assert main(["train", "--out", str(run), "--resume", "--quiet"]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 3, lines  # two warnings, one error
        assert all("warning: skipping unreadable checkpoint" in x for x in lines[:2])
        assert "error: argument --resume" in lines[2] and "no checkpoint" in lines[2]
        assert not (run / "metrics.json").exists()


class TestTrain:
    def test_tiny_train_writes_the_run_folder(self, tiny_run, capsys):
        config = json.loads((tiny_run / "config.json").read_text())
        assert config["algorithm"] == "dqn" and config["method"] == "maxconddiv"
        assert config["config"]["frames"] == 200 and config["config"]["hidden"] == [8]
        assert config["resolved"]["tau"] == 200  # the paper's 2 tau = 400
        metrics = json.loads((tiny_run / "metrics.json").read_text())
        for key in ("visited_cells", "visited_pct", "entropy", "flag_rate"):
            assert key in metrics
        assert metrics["frames"] == 200 and metrics["eval_steps"] == 100
        assert (tiny_run / "figures" / "states.png").is_file()
        assert RunFolder(tiny_run).latest_checkpoint().name == "frames_000000000200.pt"
        states = saved_states(tiny_run)
        assert states.shape == (101, 2)  # 100 steps of MountainCar: one episode
        expected = evaluate_episodes("mountaincar", [states])
        for key in ("visited_cells", "entropy", "flag_rate"):
            assert metrics[key] == pytest.approx(expected[key], rel=1e-12), key

    def test_random_and_default_out(self, tmp_path, monkeypatch, capsys):
        monkeypatch.chdir(tmp_path)
        argv = ["train", *TINY[:8], "--quiet", "--method", "random", "--seed", "3"]
        assert main(argv) == 0
        out = tmp_path / "runs" / "mountaincar-random-seed3"
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["method"] == "random" and metrics["seed"] == 3
        printed = capsys.readouterr().out
        assert "visited_cells" in printed and "frames/s" in printed
        # the random baseline has no policy to load: evaluate draws random actions,
        # by default on an env seeded seed + 10_000
        assert main(["evaluate", str(out), "--eval-steps", "40"]) == 0
        folder = out / "evaluations/seed10003-steps40"
        again = json.loads((folder / "metrics.json").read_text())
        assert again["method"] == "random" and again["seed"] == 10003
        states = saved_states(folder)
        assert states.shape == (41, 2)  # 40 steps, one episode
        start = make_env("mountaincar", seed=10003, maxconddiv=False).reset()
        assert np.array_equal(states[0], start["observation"].numpy())
        other = make_env("mountaincar", seed=3, maxconddiv=False).reset()
        assert not np.array_equal(states[0], other["observation"].numpy())
        assert np.abs(np.diff(states, axis=0)).sum() > 0  # it moved
        _, episodes = evaluate_run(out, steps=40, seed=10003)  # what it ran
        assert np.array_equal(states, np.concatenate(episodes).astype(np.float32))
        expected = evaluate_episodes("mountaincar", [states])
        assert again["visited_cells"] == expected["visited_cells"]
        assert again["entropy"] == pytest.approx(expected["entropy"], rel=1e-12)

    def test_resume_with_other_options_is_refused(self, tmp_path, capsys):
        out = tmp_path / "run"
        (out / "checkpoints").mkdir(parents=True)
        (out / "config.json").write_text(
            json.dumps(
                {
                    "algorithm": "dqn",
                    "method": "maxconddiv",
                    "config": {"env": "mountaincar", "frames": 200},
                }
            )
        )
        assert main(["train", "--out", str(out), "--resume", "--frames", "400"]) == 2
        line = one_error_line(capsys)
        assert "--frames" in line and "differs" in line

    def test_killed_run_resumes_from_the_command_line(self, tmp_path, capsys):
        from torchrl_maxconddiv.trainers import config_from_dict, train

        out, ref = tmp_path / "run", tmp_path / "ref"
        argv = ["train", *TINY, "--frames", "400", "--checkpoint-every", "200"]
        assert main([*argv, "--out", str(ref)]) == 0  # uninterrupted
        config = config_from_dict(json.loads((ref / "config.json").read_text()))
        assert train(config, out, stop_after_batches=3) is None  # "killed"
        assert main([*argv, "--out", str(out)]) == 2  # without --resume
        assert "unfinished" in one_error_line(capsys)
        assert main(["train", "--out", str(out), "--resume", "--quiet"]) == 0
        expected = json.loads((ref / "metrics.json").read_text())
        got = json.loads((out / "metrics.json").read_text())
        timing = {"train_seconds", "eval_seconds", "frames_per_second"}
        assert {k: v for k, v in got.items() if k not in timing} == {
            k: v for k, v in expected.items() if k not in timing
        }
        assert np.array_equal(saved_states(out), saved_states(ref))


class TestEvaluateAndPlot:
    def test_evaluate(self, tiny_run, tmp_path, capsys):
        out = tmp_path / "eval"
        argv = ["evaluate", str(tiny_run), "--eval-steps", "50", "--seed", "5"]
        assert main([*argv, "--out", str(out)]) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        assert metrics["eval_steps"] == 50 and metrics["seed"] == 5
        assert {"visited_cells", "visited_pct", "entropy"} <= metrics.keys()
        assert (out / "states.png").is_file() and (out / "states_kde.png").is_file()
        states = np.load(out / "evaluation_states.npz")["states"]
        assert states.shape == (51, 2)  # 50 steps of MountainCar: one episode
        _, episodes = evaluate_run(tiny_run, steps=50, seed=5)  # what it ran
        assert np.array_equal(states, np.concatenate(episodes).astype(np.float32))
        assert metrics["eval_exploration"] == "random"  # the run's own
        # the default --out, and the greedy policy: another trajectory
        assert main([*argv, "--exploration", "deterministic"]) == 0
        folder = tiny_run / "evaluations" / "seed5-steps50"
        greedy = json.loads((folder / "metrics.json").read_text())
        assert greedy["eval_exploration"] == "deterministic" and greedy["seed"] == 5
        _, episodes = evaluate_run(
            tiny_run, steps=50, seed=5, exploration="deterministic"
        )
        expected = np.concatenate(episodes).astype(np.float32)
        assert np.array_equal(saved_states(folder), expected)
        assert not np.array_equal(saved_states(folder), states)

    def test_evaluate_a_run_with_only_its_final_policy(self, tiny_run, tmp_path):
        kept = tmp_path / "kept"
        shutil.copytree(tiny_run, kept)
        for path in (kept / "checkpoints").glob("frames_*.pt"):
            path.unlink()  # what scripts/maze.sh and mujoco.sh keep
        # greedy, so that every action is the loaded Q-network's
        options = [
            "--eval-steps",
            "50",
            "--seed",
            "5",
            "--exploration",
            "deterministic",
        ]
        one, two = tmp_path / "one", tmp_path / "two"
        assert main(["evaluate", str(kept), *options, "--out", str(one)]) == 0
        assert main(["evaluate", str(tiny_run), *options, "--out", str(two)]) == 0
        checkpoint = json.loads((one / "metrics.json").read_text())["checkpoint"]
        assert Path(checkpoint).name == "policy_frames_000000000200.pt"
        checkpoint = json.loads((two / "metrics.json").read_text())["checkpoint"]
        assert Path(checkpoint).name == "frames_000000000200.pt"
        # the same policy: the same trajectory
        assert np.array_equal(saved_states(one), saved_states(two))

    def test_plot_one_and_two_runs(self, tiny_run, tmp_path, capsys):
        assert main(["plot", str(tiny_run), "--out", str(tmp_path)]) == 0
        assert (tmp_path / "learning_curves.png").stat().st_size > 0
        capsys.readouterr()
        assert main(["plot", str(tiny_run), str(tiny_run), "--out", str(tmp_path)]) == 0
        assert (tmp_path / "comparison.png").stat().st_size > 0
        # two finished runs of one env: the side-by-side picture and a table
        out = capsys.readouterr().out.splitlines()
        metrics = json.loads((tiny_run / "metrics.json").read_text())
        header, first, second = (line.split() for line in out[1:4])
        assert header == ["run", "visited_cells", "entropy", "flag_rate"]
        assert (
            first
            == second
            == [
                tiny_run.name,
                str(metrics["visited_cells"]),
                f"{metrics['entropy']:.3g}",
                f"{metrics['flag_rate']:.3g}",
            ]
        )
        png = (tmp_path / "side_by_side.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert main(["plot", str(tmp_path)]) == 2
        assert "no CSV logs" in one_error_line(capsys)


def test_thought_experiment_is_delegated(tmp_path, capsys):
    out = tmp_path / "te"
    argv = ["thought-experiment", "--trials", "2", "--steps", "5", "--out", str(out)]
    assert main([*argv, "--policies", "random"]) == 0
    config = json.loads((out / "config.json").read_text())
    assert (config["policies"], config["trials"], config["steps"]) == (["random"], 2, 5)
    metrics = json.loads((out / "metrics.json").read_text())
    assert list(metrics) == ["random"] and metrics["random"]["final_distance_mean"] > 0


def test_train_extend_from(tiny_run, tmp_path, capsys):
    """The finished 200-frame run continued to 300 frames is the 300-frame
    run from scratch; other options and a budget not above it are one line."""
    out = tmp_path / "longer"
    argv = ["train", "--extend-from", str(tiny_run), "--frames", "300"]
    assert main([*argv, "--out", str(out)]) == 0
    ref = tmp_path / "scratch"
    longer = [a if a != "200" else "300" for a in TINY]
    assert main(["train", *longer, "--checkpoint-every", "100", "--out", str(ref)]) == 0
    timing = {"train_seconds", "eval_seconds", "frames_per_second"}
    got, want = (
        {
            k: v
            for k, v in json.loads((d / "metrics.json").read_text()).items()
            if k not in timing
        }
        for d in (out, ref)
    )
    assert got == want and got["frames"] == 300
    capsys.readouterr()
    assert main([*argv, "--out", str(tmp_path / "x"), "--seed", "3"]) == 2
    assert (
        "--extend-from: takes only --frames and --out, not ['--seed']"
        in one_error_line(capsys)
    )
    assert (
        main(
            [
                "train",
                "--extend-from",
                str(tiny_run),
                "--frames",
                "200",
                "--out",
                str(tmp_path / "y"),
            ]
        )
        == 2
    )
    assert (
        "argument --frames: must be an integer above the source run's 200"
        in one_error_line(capsys)
    )
    assert (
        main(
            [
                "train",
                "--extend-from",
                str(tmp_path / "nothing"),
                "--frames",
                "300",
                "--out",
                str(tmp_path / "z"),
            ]
        )
        == 2
    )
    assert "argument --extend-from:" in one_error_line(capsys)
