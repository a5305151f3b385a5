"""``maxconddiv compare``: the runs, resuming, the summary and its intervals."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import torchrl_maxconddiv.experiments.compare as compare_module
from torchrl_maxconddiv.cli import main
from torchrl_maxconddiv.experiments.compare import (
    bootstrap_interval,
    compare,
    parse_method,
    run_folder,
)
from torchrl_maxconddiv.trainers import ConfigError, default_config, train

TINY = dict(
    frames=100,
    num_envs=2,
    frames_per_batch=50,
    init_random_frames=50,
    updates_per_batch=2,
    batch_size=16,
    eval_steps=50,
    checkpoint_every=50,
    checkpoint_eval_steps=0,
    progress_every=0,
)


@pytest.fixture(scope="module")
def two_by_two(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    lines = []
    summary = compare(
        "maze",
        ["maxconddiv", "random"],
        [0, 1],
        out,
        options=TINY,
        progress=lines.append,
    )
    return out, summary, lines


def test_every_run_is_trained_and_summarised(two_by_two):
    out, summary, lines = two_by_two
    assert len(lines) == 4 and all("training into" in line for line in lines)
    for method in ("maxconddiv", "random"):
        values, episodes = [], []
        for seed in (0, 1):
            metrics = json.loads(
                (run_folder(out, method, seed) / "metrics.json").read_text()
            )
            assert metrics["method"] == method and metrics["seed"] == seed
            assert metrics["frames"] == TINY["frames"]
            values.append(metrics["visited_cells"])
            episodes.append(metrics["train_episodes"])
        stats = summary["per_method"][method]["visited_cells"]
        assert stats["values"] == values
        assert summary["per_method"][method]["train_episodes"]["values"] == episodes
        assert stats["mean"] == pytest.approx(np.mean(values))
        low, high = stats["ci95"]
        assert min(values) <= low <= stats["mean"] <= high <= max(values)
    diff = summary["per_method"]["maxconddiv"]["visited_cells"]["minus_random"]
    mean = lambda m: summary["per_method"][m]["visited_cells"]["mean"]  # noqa: E731
    assert diff["mean"] == pytest.approx(mean("maxconddiv") - mean("random"))
    assert "minus_random" not in summary["per_method"]["random"]["visited_cells"]
    assert "coverage" in summary["metrics"]  # the maze's task metric


def test_the_summary_files_agree(two_by_two):
    out, summary, _ = two_by_two
    assert json.loads((out / "summary.json").read_text()) == summary
    with open(out / "summary.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"maxconddiv", "random"}
    stats = summary["per_method"]["random"]["visited_cells"]
    row = rows["random"]
    assert float(row["visited_cells_mean"]) == pytest.approx(stats["mean"])
    assert float(row["visited_cells_ci_low"]) == pytest.approx(stats["ci95"][0])
    assert float(row["visited_cells_ci_high"]) == pytest.approx(stats["ci95"][1])
    assert int(row["seeds"]) == 2
    diff = summary["per_method"]["maxconddiv"]["entropy"]["minus_random"]
    assert float(rows["maxconddiv"]["entropy_minus_random"]) == pytest.approx(
        diff["mean"]
    )
    # the wall time per frame and the non-finite rewards are summarised too
    assert "us_per_frame_mean" in row and "reward_nonfinite_count_mean" in row
    text = (out / "summary.md").read_text()
    assert "| maxconddiv |" in text and "Difference of means to `random`" in text


def test_a_second_call_reads_finished_runs_and_resumes_unfinished(
    tmp_path, monkeypatch
):
    out = tmp_path / "cmp"
    # maxconddiv seed 0: finished; seed 1: killed after a checkpoint; seed 2:
    # killed before its first one (a folder with a config, no checkpoint).
    compare("maze", ["maxconddiv"], [0], out, options=TINY, progress=None)
    config = default_config("maze", "maxconddiv", seed=1, **TINY)
    assert train(config, run_folder(out, "maxconddiv", 1), stop_after_batches=1) is None
    early = dict(TINY, checkpoint_every=10_000)
    config = default_config("maze", "maxconddiv", seed=2, **early)
    train(config, run_folder(out, "maxconddiv", 2), stop_after_batches=1)
    assert not list((run_folder(out, "maxconddiv", 2) / "checkpoints").glob("*.pt"))
    calls, original = [], compare_module.train
    monkeypatch.setattr(
        compare_module,
        "train",
        lambda config, folder, resume=False: (
            calls.append((config.seed, resume))
            or original(config, folder, resume=resume)
        ),
    )
    lines = []
    summary = compare(
        "maze", ["maxconddiv"], [0, 1, 2], out, options=TINY, progress=lines.append
    )
    assert calls == [(1, True), (2, False)]
    assert "finished" in lines[0] and "resuming" in lines[1] and "training" in lines[2]
    assert len(summary["per_method"]["maxconddiv"]["visited_cells"]["values"]) == 3


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(options={"no_such_option": 1}), ConfigError, "no_such_option"),
        (dict(options={"lr": -1.0}), ConfigError, "lr"),
        (dict(options={"seed": 3}), ValueError, "seed"),
        (dict(methods=["random", "random"]), ValueError, "repeat"),
        (dict(seeds=[]), ValueError, "at least one"),
        (dict(env="pong"), ValueError, "pong"),
    ],
)
def test_bad_input_fails_before_any_run(tmp_path, kwargs, error, match):
    args = dict(env="maze", methods=["maxconddiv", "random"], seeds=[0])
    args.update(kwargs)
    options = args.pop("options", TINY)
    with pytest.raises(error, match=match):
        compare(args["env"], args["methods"], args["seeds"], tmp_path, options=options)
    assert not (tmp_path / "runs").exists()


@settings(max_examples=30, deadline=None)
@given(
    st.lists(
        st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False),
        min_size=1,
        max_size=12,
    )
)
def test_bootstrap_interval_lies_within_the_values(values):
    low, high = bootstrap_interval(values, samples=500)
    assert min(values) - 1e-9 <= low <= high <= max(values) + 1e-9
    assert (low, high) == bootstrap_interval(values, samples=500)  # seeded


def test_bootstrap_interval_matches_the_normal_approximation():
    # For many values the bootstrap interval of the mean is close to
    # mean +- 1.96 * std / sqrt(n).
    values = np.random.default_rng(7).normal(3.0, 2.0, size=400)
    low, high = bootstrap_interval(values)
    half = 1.96 * values.std(ddof=1) / np.sqrt(values.size)
    assert low == pytest.approx(values.mean() - half, abs=0.08 * half)
    assert high == pytest.approx(values.mean() + half, abs=0.08 * half)
    assert bootstrap_interval([2.5]) == (2.5, 2.5)


def test_cli_compare(tmp_path, capsys):
    sets = [
        f"--set={k}={v}"
        for k, v in TINY.items()
        if k not in ("frames", "eval_steps", "progress_every")
    ]
    argv = ["compare", "--env", "maze", "--methods", "maxconddiv", "random"]
    argv += ["--seeds", "0", "--frames", "100", "--eval-steps", "50", "--quiet"]
    assert main([*argv, *sets, "--out", str(tmp_path / "c")]) == 0
    assert "| random |" in capsys.readouterr().out
    assert main([*argv, "--set", "nope=1", "--out", str(tmp_path / "d")]) == 2
    assert "--set" in capsys.readouterr().err
    # --eval-every: a checkpoint every M frames, each with a policy evaluation
    sets = [s for s in sets if "checkpoint_every" not in s]
    every = ["--eval-every", "50", "--set", "checkpoint_eval_steps=30"]
    assert main([*argv, *sets, *every, "--out", str(tmp_path / "e")]) == 0
    config = json.loads(
        (run_folder(tmp_path / "e", "maxconddiv", 0) / "config.json").read_text()
    )["config"]
    assert config["checkpoint_every"] == 50 and config["checkpoint_eval_steps"] == 30


def test_the_comparison_figures_are_drawn(two_by_two):
    out, summary, _ = two_by_two
    assert summary["figures"] == ["curves.png", "visits.png"]
    for name in summary["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "![visits.png](visits.png)" in (out / "summary.md").read_text()


def test_a_registered_method_trains_and_compares(tmp_path):
    """``register_method`` adds a reward that ``compare`` and the config accept;
    existing names and non-identifiers are refused."""
    from torchrl_maxconddiv.trainers import METHODS
    from torchrl_maxconddiv.trainers.rewards import (
        REWARDS,
        IntrinsicReward,
        register_method,
    )
    from torchrl_maxconddiv.transforms import MaxCondDivTransform

    def build(config, probe):
        return IntrinsicReward(MaxCondDivTransform(3, 1.0, replace_reward=True))

    with pytest.raises(ValueError, match="exists already"):
        register_method("maxconddiv", build)
    with pytest.raises(ValueError, match="identifier"):
        register_method("my method", build)
    register_method("tiny_window", build)
    try:
        assert "tiny_window" in METHODS
        summary = compare("maze", ["tiny_window"], [0], tmp_path, options=TINY)
        assert summary["per_method"]["tiny_window"]["visited_cells"]["mean"] > 0
        config = default_config("maze", "tiny_window")
        assert config.method == "tiny_window"
    finally:
        REWARDS.pop("tiny_window")
        METHODS.remove("tiny_window")


def test_variants_of_a_method_are_rows_of_one_comparison(tmp_path):
    """``METHOD:KEY=VALUE`` runs the method with that option in its own
    folder, beside the plain method, and is its own row of the summary."""
    methods = ["maxconddiv", "maxconddiv:split=newest:frame_stack=2", "random"]
    summary = compare("maze", methods, [0], tmp_path, options=TINY, progress=None)
    variant = tmp_path / "runs" / "maxconddiv+split=newest+frame_stack=2-seed0"
    assert run_folder(tmp_path, methods[1], 0) == variant
    saved = {
        label: json.loads((run_folder(tmp_path, label, 0) / "config.json").read_text())
        for label in methods[:2]
    }
    plain, other = (saved[m]["config"] for m in methods[:2])
    assert (plain["split"], plain["frame_stack"]) == ("halves", 1)
    assert (other["split"], other["frame_stack"]) == ("newest", 2)
    assert other["frames"] == plain["frames"] == TINY["frames"]  # shared options
    assert summary["methods"] == methods
    assert "minus_random" in summary["per_method"][methods[1]]["visited_cells"]
    rewards = [
        json.loads((run_folder(tmp_path, m, 0) / "metrics.json").read_text())[
            "train_intrinsic_reward_last_batch"
        ]
        for m in methods[:2]
    ]
    assert rewards[0] != rewards[1]
    assert f"| {methods[1]} |" in (tmp_path / "summary.md").read_text()


def test_parse_method_types_the_values():
    assert parse_method("maze", "rnd") == ("rnd", {})
    method, overrides = parse_method("maze", "maxconddiv:hidden=32,16:sigma=0.5")
    assert method == "maxconddiv"
    assert overrides == {"hidden": (32, 16), "sigma": 0.5}
    assert isinstance(overrides["sigma"], float)


@pytest.mark.parametrize(
    "label, match",
    [
        ("bogus", "unknown method 'bogus'; choose from maxconddiv"),
        ("maxconddiv:split", "expected KEY=VALUE"),
        ("maxconddiv:nope=1", "'nope' is not an option of 'maxconddiv'"),
        ("maxconddiv:seed=1", "'seed' is set by compare"),
        ("maxconddiv:tau=2:tau=3", "'tau' is given twice"),
        ("maxconddiv:sigma=wide", "sigma must be of type float"),
        ("maxconddiv:split=thirds", "split must be one of halves"),
    ],
)
def test_a_bad_variant_fails_before_any_run(tmp_path, label, match):
    with pytest.raises(ValueError, match=match):
        compare("maze", ["random", label], [0], tmp_path, options=TINY)
    assert not (tmp_path / "runs").exists()


def test_a_run_of_another_budget_or_variant_is_never_mixed_in(two_by_two, tmp_path):
    """A run folder already holding a run with other values of the options the
    comparison sets (a finished one, or one to resume) is an error naming the
    option, before any training."""
    out, _, _ = two_by_two
    for label in ("maxconddiv", "maxconddiv:split=newest"):
        target = run_folder(tmp_path, label, 0)
        target.mkdir(parents=True)
        for name in ("config.json", "metrics.json"):
            target.joinpath(name).write_bytes(
                run_folder(out, "maxconddiv", 0).joinpath(name).read_bytes()
            )
    with pytest.raises(ValueError, match="frames=100, this comparison 150"):
        compare("maze", ["maxconddiv"], [0], tmp_path, options=dict(TINY, frames=150))
    with pytest.raises(ValueError, match="split='halves', this comparison 'newest'"):
        compare("maze", ["maxconddiv:split=newest"], [0], tmp_path, options=TINY)
    # the same options (and --quiet or not) read the finished run
    quiet = dict(TINY, progress_every=100)
    summary = compare("maze", ["maxconddiv"], [0], tmp_path, options=quiet)
    assert summary["per_method"]["maxconddiv"]["visited_cells"]["values"]


def test_cli_compare_variants(tmp_path, capsys):
    argv = ["compare", "--env", "maze", "--methods", "random", "rnd:nope=1"]
    assert main([*argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--methods" in err and "'nope' is not an option of 'rnd'" in err
    assert not (tmp_path / "runs").exists()


def test_extend_from_continues_the_smaller_budget_as_from_scratch(two_by_two, tmp_path):
    """Runs of a larger budget continue their finished twins of the smaller
    one (same metrics as from scratch); a twin of other options is not used."""
    small, _, _ = two_by_two
    options = dict(TINY, frames=150)
    lines = []
    compare(
        "maze",
        ["maxconddiv"],
        [0, 1],
        tmp_path / "ext",
        options=options,
        progress=lines.append,
        extend_from=small,
    )
    assert all("extending" in line for line in lines) and len(lines) == 2
    compare(
        "maze", ["maxconddiv"], [0], tmp_path / "new", options=options, progress=None
    )
    timing = {"train_seconds", "eval_seconds", "frames_per_second"}
    got, want = (
        {
            k: v
            for k, v in json.loads(
                (run_folder(d, "maxconddiv", 0) / "metrics.json").read_text()
            ).items()
            if k not in timing
        }
        for d in (tmp_path / "ext", tmp_path / "new")
    )
    assert got == want and got["frames"] == 150
    lines.clear()
    compare(
        "maze",
        ["maxconddiv"],
        [0],
        tmp_path / "other",
        options=dict(options, gamma=0.8),
        progress=lines.append,
        extend_from=small,
    )
    assert "training into" in lines[0]
