"""``maxconddiv sweep``: one kernel reward over a grid of ``sigma`` x ``2 tau``
(the paper's Fig. 15), resumable, with one table and one heatmap.

Each grid point is a :func:`~torchrl_maxconddiv.experiments.compare.compare`
of the one method at every seed in ``<out>/sigma<s>-2tau<w>/`` (``sigma`` and
``tau = w // 2`` set in its options), so a killed sweep continues where it
stopped and a finished point is read, not rerun. Then :func:`summarize_sweep`
writes ``sweep.json``, ``sweep.csv`` and ``sweep.md`` (per point: the mean
over seeds of the visited cells with its bootstrap 95 % interval, the
entropy, and the share of non-negligible kernel entries ``kernel_share``,
which says whether the windows were in the kernel's working regime) and
``sweep.png`` (the mean visited cells on the grid). With ``baseline`` (say
``"random"``) that method runs once at the same seeds and options in
``<out>/baseline-<method>/``, and its visited cells are the reference the
table and the figure name.

Examples:
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as out:
    ...     summary = sweep(
    ...         "maze", [0.1, 1.0], [10], [0], out,
    ...         options=dict(frames=100, num_envs=2, frames_per_batch=50,
    ...                      init_random_frames=50, eval_steps=50,
    ...                      checkpoint_eval_steps=0, progress_every=0),
    ...         progress=None,
    ...     )
    >>> [(p["sigma"], p["2tau"]) for p in summary["points"]]
    [(0.1, 10), (1.0, 10)]
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_maxconddiv.experiments.compare import compare, parse_method
from torchrl_maxconddiv.trainers import config_class, default_config
from torchrl_maxconddiv.trainers.run_folder import atomic_write

__all__ = [
    "KERNEL_METHODS",
    "baseline_folder",
    "point_folder",
    "summarize_sweep",
    "sweep",
]

#: The methods whose reward has a kernel width and a window to sweep.
KERNEL_METHODS = ("maxconddiv", "maxjdiv", "cmmd")
#: The per-point metrics of the sweep's table (each a mean over seeds).
SWEPT = ("visited_cells", "entropy", "kernel_share")


def point_folder(out: str | os.PathLike, sigma: float, width: int) -> Path:
    """The ``compare`` folder of one grid point."""
    return Path(out) / f"sigma{sigma:g}-2tau{width}"


def baseline_folder(out: str | os.PathLike, method: str) -> Path:
    """The ``compare`` folder of the sweep's reference method."""
    return Path(out) / f"baseline-{method}"


def sweep(
    env: str,
    sigmas: Sequence[float],
    widths: Sequence[int],
    seeds: Sequence[int],
    out: str | os.PathLike,
    *,
    method: str = "maxconddiv",
    options: Mapping[str, Any] | None = None,
    baseline: str | None = None,
    progress: Callable[[str], None] | None = print,
    summarize_only: bool = False,
) -> dict[str, Any]:
    """Runs ``method`` at every ``sigma`` x ``2 tau`` (``widths``) and seed.

    Args:
        env (str): an env name of :func:`~torchrl_maxconddiv.envs.make_env`.
        sigmas (sequence of float): kernel widths, ``> 0``.
        widths (sequence of int): windows ``2 tau``, even, ``>= 2``.
        seeds (sequence of int): the seeds of every point.
        out (path): the sweep folder.

    Keyword Args:
        method (str): one of :data:`KERNEL_METHODS`. Defaults to
            ``"maxconddiv"``.
        options (mapping, optional): config fields for every run, as
            ``compare``'s (``sigma`` and ``tau`` are the sweep's own).
        baseline (str, optional): a method of ``compare`` (e.g. ``"random"``)
            run first at the same seeds with the ``options`` its config has:
            the reference of the table (``summary["baseline"]``).
        progress (callable, optional): one line per grid point and per run.
        summarize_only (bool): train nothing; write the table of the points
            (and the baseline) whose comparison has finished, for a sweep
            still running (``"finished_only": true`` in ``sweep.json``, the
            count of points planned beside it): a point counts once its
            comparison has finished at exactly ``seeds``. Defaults to
            ``False``.

    Returns:
        the summary (also ``<out>/sweep.json``).
    """
    if method not in KERNEL_METHODS:
        raise ValueError(
            f"method: sweep varies a kernel reward ({', '.join(KERNEL_METHODS)}), "
            f"got {method!r}."
        )
    if not sigmas or not widths:
        raise ValueError("sweep needs at least one sigma and one width.")
    for sigma in sigmas:
        if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
            raise ValueError(
                f"sigmas: each must be a finite number > 0, got {sigma!r}."
            )
    for width in widths:
        if not (isinstance(width, int) and width >= 2 and width % 2 == 0):
            raise ValueError(
                f"widths: each 2 tau must be an even integer >= 2, got {width!r}."
            )
    if len(set(sigmas)) != len(sigmas) or len(set(widths)) != len(widths):
        raise ValueError(f"sigmas and widths must not repeat: {sigmas}, {widths}.")
    options = dict(options or {})
    for key in ("sigma", "tau"):
        if key in options:
            raise ValueError(f"options: {key!r} is set by sweep itself.")
    if baseline is not None:
        try:
            base_method, _ = parse_method(env, baseline)
        except ValueError as exc:
            reason = str(exc).removeprefix("methods: ")
            raise ValueError(f"baseline: {reason}") from None
        fields = {f.name for f in dataclasses.fields(config_class(env, base_method))}
        base_options = {k: v for k, v in options.items() if k in fields}
    points = [(float(s), int(w)) for s in sigmas for w in widths]
    for sigma, width in points:  # every point's options valid before any run
        for seed in seeds:
            default_config(
                env, method, seed=seed, **options, sigma=sigma, tau=width // 2
            ).check()
    if summarize_only:
        done = [p for p in points if _summarized(point_folder(out, *p), seeds)]
        if baseline is not None and not _summarized(
            baseline_folder(out, baseline), seeds
        ):
            baseline = None
        return summarize_sweep(
            out,
            env=env,
            method=method,
            points=done,
            seeds=seeds,
            baseline=baseline,
            planned=len(points),
        )
    say = progress or (lambda line: None)
    if baseline is not None:
        say(f"[baseline] {baseline}")
        compare(
            env,
            [baseline],
            seeds,
            baseline_folder(out, baseline),
            options=base_options,  # those of its config
            progress=progress,
        )
    for i, (sigma, width) in enumerate(points, 1):
        say(f"[point {i}/{len(points)}] sigma {sigma:g}, 2 tau {width}")
        compare(
            env,
            [method],
            seeds,
            point_folder(out, sigma, width),
            options={**options, "sigma": sigma, "tau": width // 2},
            progress=progress,
        )
    return summarize_sweep(
        out, env=env, method=method, points=points, seeds=seeds, baseline=baseline
    )


def summarize_sweep(
    out: str | os.PathLike,
    *,
    env: str,
    method: str,
    points: Sequence[tuple[float, int]],
    seeds: Sequence[int],
    baseline: str | None = None,
    planned: int | None = None,
) -> dict[str, Any]:
    """Reads every point's ``summary.json`` (and the baseline's) and writes
    the sweep's files; with ``planned`` (the grid's size), the table says
    that it holds the points finished so far."""
    out = Path(out)
    rows = []
    for sigma, width in points:
        row: dict[str, Any] = {"sigma": sigma, "2tau": width}
        row.update(_means(point_folder(out, sigma, width), method))
        rows.append(row)
    result = {"env": env, "method": method, "seeds": list(seeds), "points": rows}
    if planned is not None:
        result.update(finished_only=True, points_planned=planned)
    if baseline is not None:
        result["baseline"] = {
            "method": baseline,
            **_means(baseline_folder(out, baseline), baseline),
        }
    atomic_write(
        out / "sweep.json",
        lambda tmp: Path(tmp).write_text(json.dumps(result, indent=2) + "\n"),
    )
    atomic_write(out / "sweep.csv", lambda tmp: _write_csv(tmp, rows))
    atomic_write(out / "sweep.md", lambda tmp: Path(tmp).write_text(_markdown(result)))
    result["figure"] = _figure(out, rows, _baseline_text(result))
    return result


def _summarized(folder: Path, seeds: Sequence[int]) -> bool:
    """``folder``'s comparison has finished at exactly ``seeds`` (a point run
    at other seeds, e.g. one seed at a time, is not in a table of these)."""
    path = folder / "summary.json"
    if not path.exists():
        return False
    return sorted(json.loads(path.read_text())["seeds"]) == sorted(seeds)


def _means(folder: Path, method: str) -> dict[str, Any]:
    """The :data:`SWEPT` means and intervals of ``method`` in a compare folder."""
    stats = json.loads((folder / "summary.json").read_text())["per_method"][method]
    row: dict[str, Any] = {}
    for key in SWEPT:
        if key in stats:
            row[key] = stats[key]["mean"]
            row[f"{key}_ci95"] = stats[key]["ci95"]
        else:
            row[key], row[f"{key}_ci95"] = None, None
    return row


def _baseline_text(result: Mapping[str, Any]) -> str | None:
    base = result.get("baseline")
    if base is None or base["visited_cells"] is None:
        return None
    low, high = base["visited_cells_ci95"]
    return (
        f"{base['method']} (same seeds and options): "
        f"{_fmt(base['visited_cells'])} [{_fmt(low)}, {_fmt(high)}] visited cells"
    )


def _write_csv(path, rows) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            [
                "sigma",
                "2tau",
                *[f"{k}_{p}" for k in SWEPT for p in ("mean", "ci_low", "ci_high")],
            ]
        )
        for row in rows:
            cells = [row["sigma"], row["2tau"]]
            for key in SWEPT:
                ci = row[f"{key}_ci95"] or [None, None]
                cells += [row[key], *ci]
            writer.writerow(["" if c is None else c for c in cells])


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3g}"


def _markdown(result: Mapping[str, Any]) -> str:
    rows = result["points"]
    sigmas = sorted({r["sigma"] for r in rows})
    widths = sorted({r["2tau"] for r in rows})
    at = {(r["sigma"], r["2tau"]): r for r in rows}
    lines = [
        f"# Sweep of {result['method']} on {result['env']}",
        "",
        f"Seeds: {', '.join(map(str, result['seeds']))}. Each cell: mean visited "
        "cells over seeds [bootstrap 95 % interval]; kernel share (the share of "
        "off-diagonal kernel entries above 1e-3 in the training windows) below.",
        "",
    ]
    if result.get("finished_only") and len(rows) < result["points_planned"]:
        lines += [
            f"The points finished so far: {len(rows)} of "
            f"{result['points_planned']} (the sweep is still running).",
            "",
        ]
    lines += [
        "| sigma \\ 2 tau | " + " | ".join(map(str, widths)) + " |",
        "|---|" + "---|" * len(widths),
    ]
    for sigma in sigmas:
        cells = []
        for width in widths:
            r = at.get((sigma, width))
            if r is None or r["visited_cells"] is None:
                cells.append("-")
                continue
            low, high = r["visited_cells_ci95"]
            cells.append(
                f"{_fmt(r['visited_cells'])} [{_fmt(low)}, {_fmt(high)}]"
                f"<br>share {_fmt(r['kernel_share'])}"
            )
        lines.append(f"| {sigma:g} | " + " | ".join(cells) + " |")
    reference = _baseline_text(result)
    if reference is not None:
        lines += ["", f"Reference: {reference}."]
    return "\n".join(lines) + "\n\n![sweep.png](sweep.png)\n"


def _figure(out: Path, rows, reference: str | None = None) -> str:
    from matplotlib.figure import Figure

    sigmas = sorted({r["sigma"] for r in rows})
    widths = sorted({r["2tau"] for r in rows})
    grid = np.full((len(sigmas), len(widths)), np.nan)
    for r in rows:
        if r["visited_cells"] is not None:
            grid[sigmas.index(r["sigma"]), widths.index(r["2tau"])] = r["visited_cells"]
    fig = Figure(figsize=(1.2 * len(widths) + 2.5, 0.8 * len(sigmas) + 2))
    ax = fig.subplots()
    image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(widths)), [str(w) for w in widths])
    ax.set_yticks(range(len(sigmas)), [f"{s:g}" for s in sigmas])
    title = "visited cells (mean over seeds)"
    if reference is not None:
        title += f"\n{reference}"
    ax.set(xlabel="2 tau", ylabel="sigma", title=title)
    for i in range(len(sigmas)):
        for j in range(len(widths)):
            if np.isfinite(grid[i, j]):
                ax.text(j, i, f"{grid[i, j]:.0f}", ha="center", va="center", color="w")
    fig.colorbar(image, ax=ax)
    path = out / "sweep.png"
    atomic_write(
        path, lambda tmp: fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight")
    )
    return path.name
