"""``maxconddiv sweep``: the grid of compare folders, resume, summary, errors."""

from __future__ import annotations

import json

import pytest

from torchrl_maxconddiv.cli import main
from torchrl_maxconddiv.experiments import compare as compare_module
from torchrl_maxconddiv.experiments import sweep as sweep_module
from torchrl_maxconddiv.experiments.sweep import point_folder, sweep

TINY = dict(
    frames=100,
    num_envs=2,
    frames_per_batch=50,
    init_random_frames=50,
    eval_steps=50,
    checkpoint_eval_steps=0,
    progress_every=0,
)


def test_each_point_is_a_compare_run_with_its_sigma_and_tau(tmp_path):
    summary = sweep(
        "maze", [0.3, 2.0], [6, 10], [0, 1], tmp_path, options=TINY, progress=None
    )
    assert [(p["sigma"], p["2tau"]) for p in summary["points"]] == [
        (0.3, 6),
        (0.3, 10),
        (2.0, 6),
        (2.0, 10),
    ]
    for point in summary["points"]:
        folder = point_folder(tmp_path, point["sigma"], point["2tau"])
        own = json.loads((folder / "summary.json").read_text())["per_method"][
            "maxconddiv"
        ]
        assert point["visited_cells"] == own["visited_cells"]["mean"]
        assert point["kernel_share"] == own["kernel_share"]["mean"]
        for seed in (0, 1):
            config = json.loads(
                (folder / "runs" / f"maxconddiv-seed{seed}" / "config.json").read_text()
            )
            assert config["config"]["sigma"] == point["sigma"]
            assert 2 * config["config"]["tau"] == point["2tau"]
    shares = {(p["sigma"], p["2tau"]): p["kernel_share"] for p in summary["points"]}
    assert shares[(0.3, 6)] < shares[(2.0, 6)]  # a wider kernel sees more neighbours
    for name in ("sweep.json", "sweep.csv", "sweep.md", "sweep.png"):
        assert (tmp_path / name).stat().st_size > 0
    table = (tmp_path / "sweep.md").read_text()
    assert "| 0.3 |" in table and "| 2 |" in table


def test_a_baseline_runs_at_the_same_seeds_and_is_the_reference(tmp_path):
    summary = sweep(
        "maze", [1.0], [6], [0, 1], tmp_path, options=TINY, baseline="random",
        progress=None,
    )  # fmt: skip
    runs = tmp_path / "baseline-random" / "runs"
    cells = [
        json.loads((runs / f"random-seed{s}" / "metrics.json").read_text())[
            "visited_cells"
        ]
        for s in (0, 1)
    ]
    base = summary["baseline"]
    assert base["method"] == "random"
    assert base["visited_cells"] == pytest.approx(sum(cells) / 2)
    for seed in (0, 1):
        config = json.loads((runs / f"random-seed{seed}" / "config.json").read_text())
        assert config["config"]["frames"] == TINY["frames"]
    table = (tmp_path / "sweep.md").read_text()
    assert (
        f"Reference: random (same seeds and options): {base['visited_cells']:.3g}"
        in table
    )
    assert json.loads((tmp_path / "sweep.json").read_text())["baseline"] == base


def test_an_unknown_baseline_is_named_before_training(tmp_path):
    with pytest.raises(ValueError, match="baseline: 'nope'"):
        sweep("maze", [1.0], [6], [0], tmp_path, baseline="nope", progress=None)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "bad, match", [({"bogus": 1}, "bogus"), ({"gamma": 2.0}, "gamma")]
)
def test_options_the_swept_method_refuses_stop_before_the_baseline(
    tmp_path, bad, match
):
    # the baseline (random) has neither key: it would train first, then the
    # first point would fail
    with pytest.raises(ValueError, match=match):
        sweep(
            "maze",
            [1.0],
            [6],
            [0],
            tmp_path,
            baseline="random",
            options={**TINY, **bad},
            progress=None,
        )
    assert not any(tmp_path.iterdir())


def test_summarize_only_tables_the_finished_points_and_trains_nothing(
    tmp_path, monkeypatch
):
    sweep("maze", [1.0], [6], [0], tmp_path, options=TINY, progress=None)
    trained = []
    monkeypatch.setattr(compare_module, "train", lambda *a, **k: trained.append(a))
    result = sweep(
        "maze",
        [1.0, 2.0],
        [6, 8],
        [0],
        tmp_path,
        options=TINY,
        baseline="random",
        progress=None,
        summarize_only=True,
    )
    assert trained == []
    assert [(r["sigma"], r["2tau"]) for r in result["points"]] == [(1.0, 6)]
    assert result["finished_only"] and result["points_planned"] == 4
    assert "baseline" not in result  # its runs never ran
    assert not point_folder(tmp_path, 2.0, 8).exists()
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert saved["points_planned"] == 4
    assert "1 of 4" in (tmp_path / "sweep.md").read_text()
    # at other seeds the point is not finished (a sweep run seed by seed)
    result = sweep(
        "maze", [1.0], [6], [0, 1], tmp_path, options=TINY, summarize_only=True
    )
    assert result["points"] == [] and trained == []
    # the whole grid finished: the page says nothing of a running sweep
    result = sweep("maze", [1.0], [6], [0], tmp_path, options=TINY, summarize_only=True)
    assert len(result["points"]) == 1 and result["points_planned"] == 1
    assert "still running" not in (tmp_path / "sweep.md").read_text()


def test_a_second_call_reads_finished_points(tmp_path, monkeypatch):
    sweep("maze", [1.0], [6], [0], tmp_path, options=TINY, progress=None)
    calls = []
    monkeypatch.setattr(compare_module, "train", lambda *a, **k: calls.append(a))
    again = sweep("maze", [1.0], [6], [0], tmp_path, options=TINY, progress=None)
    assert calls == [] and again["points"][0]["visited_cells"] is not None


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(method="rnd"), "kernel reward"),
        (dict(sigmas=[0.0]), "sigmas"),
        (dict(widths=[5]), "widths"),
        (dict(widths=[6, 6]), "repeat"),
        (dict(options={"tau": 3}), "set by sweep"),
    ],
)
def test_bad_input_names_it(tmp_path, kwargs, match):
    args = dict(env="maze", sigmas=[1.0], widths=[6], seeds=[0], out=tmp_path)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        sweep(**args, progress=None)
    assert not any(tmp_path.iterdir())  # nothing trained


def test_the_command_line(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(
        [
            "sweep",
            "--env",
            "maze",
            "--sigmas",
            "1",
            "--widths",
            "6",
            "--seeds",
            "0",
            "--frames",
            "100",
            "--eval-steps",
            "50",
            "--quiet",
            "--out",
            str(out),
            "--set",
            "num_envs=2",
            "--set",
            "frames_per_batch=50",
            "--set",
            "init_random_frames=50",
            "--set",
            "checkpoint_eval_steps=0",
        ]
    )
    assert code == 0 and "Sweep of maxconddiv on maze" in capsys.readouterr().out
    assert (
        main(
            [
                "sweep",
                "--env",
                "maze",
                "--sigmas",
                "1",
                "--widths",
                "6",
                "--out",
                str(out),
                "--set",
                "tau=3",
            ]
        )
        == 2
    )
    assert "varies" in capsys.readouterr().err
    assert sweep_module.KERNEL_METHODS == ("maxconddiv", "maxjdiv", "cmmd")


def test_the_command_line_names_a_bad_baseline(tmp_path, capsys):
    args = ["sweep", "--env", "maze", "--sigmas", "1", "--widths", "6"]
    code = main([*args, "--baseline", "nope", "--out", str(tmp_path / "s")])
    assert code == 2
    err = capsys.readouterr().err
    assert "baseline: 'nope'" in err and len(err.strip().splitlines()) == 1
