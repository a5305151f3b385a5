"""The README, the docs pages and the tutorials run as written."""

from __future__ import annotations

import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_readme_names_the_commands_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "make test" in readme and "make demo" in readme
    assert "make test" in ci


@pytest.mark.slow
def test_tutorial_reward_free_ppo_step():
    module = runpy.run_path(str(ROOT / "tutorials" / "reward_free_ppo_step.py"))
    rewards = module["main"](frames_per_batch=100, batches=2)
    assert len(rewards) == 2 and all(r > 0 for r in rewards)


@pytest.mark.slow
def test_demo_runs():
    out = subprocess.run(
        [sys.executable, "-m", "torchrl_maxconddiv.demo", "--steps", "60"],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout
    assert "all finite: True" in out
