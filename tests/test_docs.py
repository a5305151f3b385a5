"""The README, the docs pages and the tutorials run as written."""

from __future__ import annotations

import re
import runpy
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from test_batched import log_window_rewards

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def python_blocks():
    for page in PAGES:
        for i, code in enumerate(BLOCK.findall(page.read_text())):
            yield pytest.param(code, id=f"{page.name}-{i}")


@pytest.mark.parametrize("code", list(python_blocks()))
def test_markdown_python_block_runs(code):
    exec(compile(code, "<markdown>", "exec"), {"__name__": "__docs__"})


def test_readme_has_a_quickstart_of_at_most_ten_lines():
    blocks = BLOCK.findall((ROOT / "README.md").read_text())
    assert blocks, "README has no python block"
    assert len([line for line in blocks[0].splitlines() if line.strip()]) <= 10


def reference_of(data, tau, sigma, *, round_actions=False):
    """The float64 reference rewards of a ``[T]`` rollout (one env, from an
    episode start); ``round_actions``: the env received them to two decimals."""
    action = data["action"].double().numpy()
    return log_window_rewards(
        data["observation"].numpy(),
        np.round(action, 2) if round_actions else action,
        data["next", "observation"].numpy(),
        data["next", "done"].numpy(),
        tau,
        sigma,
    )


def test_readme_quickstart_rewards_equal_the_reference():
    """Every step of the quickstart's rollout, not only the one its assertion
    checks: the reference's reward with tau = 50, sigma = 1."""
    code = BLOCK.findall((ROOT / "README.md").read_text())[0]
    namespace = {"__name__": "__docs__"}
    exec(compile(code, "<README quickstart>", "exec"), namespace)
    rollout = namespace["rollout"]
    assert rollout.shape == (200,)  # one episode: Pendulum truncates at 200
    expected = reference_of(rollout, 50, 1.0)
    assert (np.abs(expected[1:]) > 0.01).mean() > 0.9  # not a zero reward
    got = namespace["intrinsic"].squeeze(-1).double().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)


def test_readme_names_the_commands_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in readme and "make demo" in readme
    assert "make test" in ci


@pytest.mark.slow
def test_tutorial_reward_free_ppo_step():
    """The reward PPO trains on in the tutorial is MaxCondDiv's (tau = 25,
    sigma = 1) on the rounded observations and actions, windows carried across
    the collector's batches; the returned means are those of the batches."""
    module = runpy.run_path(str(ROOT / "tutorials" / "reward_free_ppo_step.py"))
    batches, collector_class = [], module["Collector"]

    class RecordingCollector(collector_class):
        def __iter__(self):
            for batch in super().__iter__():
                batches.append(batch.clone())
                yield batch

    module["main"].__globals__["Collector"] = RecordingCollector
    rewards = module["main"](frames_per_batch=100, batches=2)
    assert len(batches) == 2 and [b.shape for b in batches] == [(100,)] * 2
    data = torch.cat(batches, 0)
    expected = reference_of(data, 25, 1.0, round_actions=True)
    assert (np.abs(expected[1:]) > 0.01).mean() > 0.9  # not a zero reward
    got = data["next", "reward"].squeeze(-1).double().numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-7)
    means = [b["next", "intrinsic_reward"].mean().item() for b in batches]
    assert rewards == pytest.approx(means, rel=1e-6)


def test_demo_prints_the_reference_rewards(monkeypatch, capsys):
    """The demo's table (MountainCar, rounding, sigma = 0.1, 2 tau = 400) shows
    the reference rewards of its rollout, to the printed 6 decimals."""
    from torchrl_maxconddiv import demo

    rollouts, make_env = [], demo.make_env

    def recording_make_env(*args, **kwargs):
        env = make_env(*args, **kwargs)
        rollout = env.rollout

        def recorded(*a, **k):
            rollouts.append(rollout(*a, **k))
            return rollouts[-1]

        env.rollout = recorded
        return env

    monkeypatch.setattr(demo, "make_env", recording_make_env)
    demo.main(["--steps", "60"])
    out = capsys.readouterr().out
    data = rollouts[-1]  # (check_env_specs rolls out first)
    assert data.shape == (60,) and not data["next", "done"].any()
    obs = data["next", "observation"].double().numpy()
    np.testing.assert_allclose(obs, np.round(obs, 2), rtol=0, atol=1e-6)  # rounded
    expected = reference_of(data, 200, 0.1)
    rows = re.findall(r"^\s*(\d+)\s+(-?\d+\.\d{6})$", out, re.M)
    assert [int(t) for t, _ in rows] == list(range(0, 60, 3))
    printed = np.array([float(r) for _, r in rows])
    assert (np.abs(printed) > 1e-2).mean() > 0.7  # not a zero reward
    np.testing.assert_allclose(printed, expected[::3], rtol=0, atol=6e-7)
    summary = re.search(r"reward mean (\S+), max (\S+);", out)
    assert float(summary[1]) == pytest.approx(expected.mean(), abs=6e-7)
    assert float(summary[2]) == pytest.approx(expected.max(), abs=6e-7)


@pytest.mark.slow
def test_demo_runs():
    """The installed entry point runs (the numbers: the test above)."""
    out = subprocess.run(
        [sys.executable, "-m", "torchrl_maxconddiv.demo", "--steps", "60"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout
    assert "all finite: True" in out


def test_transform_page_signature_is_the_class_signature():
    # docs/transform.md opens with MaxCondDivTransform's signature written out:
    # every parameter, in order, with its default, as the class has them.
    import inspect

    from torchrl_maxconddiv import MaxCondDivTransform

    text = (ROOT / "docs" / "transform.md").read_text()
    block = re.search(r"MaxCondDivTransform\((.*?)\n\)", text, re.S).group(1)
    written = []
    for item in block.replace("\n", " ").split(","):
        item = item.strip()
        if item in ("", "*"):
            continue
        name, _, default = item.partition("=")
        written.append((name.strip(), default.strip() or None))
    params = inspect.signature(MaxCondDivTransform).parameters.values()
    actual = [
        (p.name, None if p.default is inspect.Parameter.empty else repr(p.default))
        for p in params
    ]
    normalise = {'"': "'"}
    written = [
        (n, None if d is None else d.translate(str.maketrans(normalise)))
        for n, d in written
    ]
    assert written == actual
