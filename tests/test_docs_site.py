"""The generated pages of the docs site (docs/_generate.py) cover everything."""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "docs"))
import _generate  # noqa: E402  (docs/_generate.py)


def test_every_public_name_has_an_entry_or_a_link(tmp_path):
    modules = _generate.api_pages(tmp_path)
    assert "torchrl_maxconddiv" in modules
    assert not any(part.startswith("_") for m in modules for part in m.split("."))
    for name in modules:
        page = (tmp_path / f"{name}.rst").read_text()
        assert f".. automodule:: {name}" in page
        for export in getattr(importlib.import_module(name), "__all__", []):
            here = f"{name}.{export}\n" in page
            linked = f".{export}`" in page
            assert here or linked, f"{name}.{export} is not on the API pages"
    index = (tmp_path / "index.rst").read_text()
    assert all(f"   {m}\n" in index for m in modules)


def test_each_object_is_described_once(tmp_path):
    _generate.api_pages(tmp_path)
    described = [
        line.split("::", 1)[1].strip().rsplit(".", 1)[1]
        for page in tmp_path.glob("*.rst")
        for line in page.read_text().splitlines()
        if line.startswith((".. autoclass::", ".. autofunction::"))
    ]
    # the package re-exports ccsd & co.: described in their module only
    assert described.count("ccsd") == 1
    assert described.count("MaxCondDivTransform") == 1


def test_cli_page_lists_every_command_and_option(tmp_path):
    from torchrl_maxconddiv import cli

    _generate.cli_page(tmp_path / "cli.md")
    page = (tmp_path / "cli.md").read_text()
    for command in ("train", "compare", "evaluate", "thought-experiment", "plot"):
        assert f"## `maxconddiv {command}`" in page
    parser = cli._parser()
    (commands,) = [a for a in parser._actions if hasattr(a, "choices") and a.choices]
    for sub in commands.choices.values():
        for action in sub._actions:
            for option in action.option_strings:
                if option not in ("-h", "--help"):
                    assert f"`{option}`" in page
    assert "--split" in page  # the thought experiment's own parser
