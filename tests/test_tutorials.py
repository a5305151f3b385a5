"""The tutorials' shape (they are executed once, by the docs build: `make docs`).

Each ``tutorials/NN_name.py`` is a jupytext percent-format notebook that opens
with what it teaches, has a small budget behind ``TUTORIAL_SMALL=1`` and ends
with what to read next. Executing them here as well would run them twice in
CI; the docs build fails on any error in a cell.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))
import _generate  # noqa: E402  (docs/_generate.py)

TUTORIALS = _generate.tutorial_sources(ROOT)


def test_the_required_tutorials_exist():
    numbers = {path.name[:2] for path in TUTORIALS}
    assert {"01", "02", "04", "06"} <= numbers


@pytest.mark.parametrize("path", TUTORIALS, ids=lambda p: p.stem)
class TestTutorial:
    def test_opens_with_what_you_will_learn(self, path):
        head = path.read_text().split("# %%\n", 1)[0]
        assert head.startswith("# %% [markdown]\n# # Tutorial ")
        assert "**What you will learn**" in head
        assert "TUTORIAL_SMALL=1" in head

    def test_reads_the_small_switch(self, path):
        assert 'os.environ.get("TUTORIAL_SMALL") == "1"' in path.read_text()

    def test_ends_with_what_to_read_next(self, path):
        last_cell = path.read_text().rsplit("# %%", 1)[1]
        assert last_cell.startswith(" [markdown]")
        assert "## What to read next" in last_cell

    def test_shows_a_figure(self, path):
        assert "plt.show()" in path.read_text()

    def test_is_a_notebook(self, path, tmp_path):
        pytest.importorskip("jupytext")
        import nbformat

        _generate.tutorial_notebooks(ROOT, tmp_path)
        notebook = nbformat.read(tmp_path / f"{path.stem}.ipynb", as_version=4)
        nbformat.validate(notebook)
        kinds = {cell.cell_type for cell in notebook.cells}
        assert kinds == {"markdown", "code"}
        assert notebook.metadata["kernelspec"]["name"] == "python3"
        assert not any(cell.get("outputs") for cell in notebook.cells)
