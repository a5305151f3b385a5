"""Pages ``docs/conf.py`` generates into ``docs/_generated/`` at every build.

- ``api/<module>.rst``: one page per public module of ``torchrl_maxconddiv``
  (no ``_`` in its dotted name), documenting every name of its ``__all__``.
  A name defined in another public module that lists it is a link to that
  module's entry, so each object is described once; a name whose home is
  private (``_compat``, ``_cpu_kernel``) is described by the first public
  module that exports it.
- ``cli.md``: the ``maxconddiv`` command line, read from its argparse parser
  (``torchrl_maxconddiv.cli._parser``) and, for ``thought-experiment``, from
  the experiment's own ``--help``.
- ``tutorials/NN_name.ipynb``: the jupytext percent-format sources of
  ``tutorials/`` as notebooks without outputs (myst-nb executes them).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import inspect
import io
import pkgutil
import shutil
from pathlib import Path

PACKAGE = "torchrl_maxconddiv"
KERNELSPEC = {"name": "python3", "display_name": "Python 3", "language": "python"}


def _write(path: Path, text: str) -> None:
    """Writes only on change, so Sphinx rebuilds only what changed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.exists() or path.read_text() != text:
        path.write_text(text)


# ------------------------------------------------------------------------ API
def public_modules() -> list[str]:
    """Dotted names of the package's public modules, the package first."""
    package = importlib.import_module(PACKAGE)
    names = [PACKAGE]
    for info in pkgutil.walk_packages(package.__path__, f"{PACKAGE}."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return sorted(names, key=lambda n: (n != PACKAGE, n))


def _exports(module) -> list[str]:
    return list(getattr(module, "__all__", []))


def _home(obj) -> str | None:
    """The module an object is defined in, for functions and classes."""
    if inspect.isclass(obj) or inspect.isfunction(obj):
        return getattr(obj, "__module__", None)
    return None


def _directive(obj) -> str:
    if inspect.isclass(obj):
        return "autoclass"
    if inspect.isfunction(obj) or inspect.isbuiltin(obj):
        return "autofunction"
    return "autodata"


def _all_modules() -> list[str]:
    """Every module of the package, private ones included."""
    package = importlib.import_module(PACKAGE)
    found = [PACKAGE]
    found += [m.name for m in pkgutil.walk_packages(package.__path__, f"{PACKAGE}.")]
    return found


def _data_docs() -> dict[tuple[int, str], tuple[str, list[str]]]:
    """``(id(value), name) -> (module, #: comment lines)`` of module-level data
    with a doc comment, at the module that assigns it."""
    from sphinx.pycode import ModuleAnalyzer

    docs = {}
    for name in _all_modules():
        module = importlib.import_module(name)
        analyzer = ModuleAnalyzer.for_module(name)
        analyzer.analyze()
        for (scope, attr), lines in analyzer.attr_docs.items():
            if scope == "" and hasattr(module, attr):
                docs[(id(getattr(module, attr)), attr)] = (name, list(lines))
    return docs


def _data_entry(name: str, export: str, lines: list[str]) -> list[str]:
    """A ``py:data`` entry with the doc comment (autodoc's ``autodata`` would
    show the docstring of the value's type for data without a comment)."""
    body = [f"   {line}" if line else "" for line in lines]
    return [f".. py:data:: {name}.{export}", "", *body, ""]


def api_pages(out: Path) -> list[str]:
    """Writes ``out/<module>.rst`` and ``out/index.rst``; returns the modules."""
    modules = public_modules()
    exported = {m: set(_exports(importlib.import_module(m))) for m in modules}
    data_docs = _data_docs()
    described: dict[int, str] = {}  # id(object) -> "module.name" described
    for name in modules:
        module = importlib.import_module(name)
        title = f"``{name}``"
        lines = [title, "=" * len(title), "", f".. automodule:: {name}", ""]
        links = []
        for export in _exports(module):
            obj = getattr(module, export)
            directive = _directive(obj)
            home = _home(obj)
            if directive == "autodata":
                home, comment = data_docs.get((id(obj), export), (None, []))
            if home and home != name and export in exported.get(home, ()):
                links.append(f"- :py:obj:`{home}.{export}`")
                continue
            if directive == "autodata":
                lines += _data_entry(name, export, comment)
                continue
            if id(obj) in described:
                links.append(f"- :py:obj:`{described[id(obj)]}`")
                continue
            described[id(obj)] = f"{name}.{export}"
            lines.append(f".. {directive}:: {name}.{export}")
            if inspect.isclass(obj):
                lines.append("   :members:")
            lines.append("")
        if links:
            lines += [
                "Also exported here",
                "------------------",
                "",
                "Described in the module that defines them:",
                "",
                *links,
                "",
            ]
        _write(out / f"{name}.rst", "\n".join(lines))
    index = [
        "API reference",
        "=============",
        "",
        "Every public module of the package and every name of its ``__all__``,",
        "from the docstrings (their ``Examples`` run in CI as doctests).",
        "",
        ".. toctree::",
        "   :maxdepth: 1",
        "",
        *[f"   {m}" for m in modules],
        "",
    ]
    _write(out / "index.rst", "\n".join(index))
    return modules


# ------------------------------------------------------------------------ CLI
def _option_row(action: argparse.Action) -> str:
    names = ", ".join(f"`{s}`" for s in action.option_strings) or f"`{action.dest}`"
    if action.choices is not None and not isinstance(action.choices, dict):
        value = " \\| ".join(str(c) for c in action.choices)
    elif action.nargs == 0:
        value = ""
    else:
        value = str(action.metavar or action.dest.upper())
    if action.nargs in ("+", "*"):
        value = f"{value} ..."
    required = "yes" if action.required else ""
    default = action.default
    if isinstance(default, list):
        default = " ".join(map(str, default))
    hidden = default in (None, argparse.SUPPRESS, "") or action.nargs == 0
    shown = "" if hidden else f"`{default}`"
    text = (action.help or "").replace("%%", "%").replace("|", "\\|")
    value = f"`{value}`" if value else ""
    return f"| {names} | {value} | {required} | {shown} | {text} |"


def _parser_section(parser: argparse.ArgumentParser, level: str) -> list[str]:
    lines = ["```text", parser.format_usage().strip(), "```", ""]
    if parser.description:
        lines += [parser.description.replace("%%", "%"), ""]
    actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction)]
    actions = [a for a in actions if not isinstance(a, argparse._SubParsersAction)]
    if actions:
        lines += [
            "| option | value | required | default | what |",
            "|---|---|---|---|---|",
            *[_option_row(a) for a in actions],
            "",
        ]
    return lines


def cli_page(path: Path) -> None:
    """Writes the command-line reference, read from the parsers."""
    from torchrl_maxconddiv import cli
    from torchrl_maxconddiv.experiments import thought_experiment

    parser = cli._parser()
    lines = [
        "# Command line: `maxconddiv`",
        "",
        "Generated from the parser in `torchrl_maxconddiv/cli.py` at every docs",
        "build; `maxconddiv <command> --help` prints the same. Bad arguments exit",
        "with code 2 and one line on stderr naming the argument.",
        "",
        *_parser_section(parser, "#"),
    ]
    (commands,) = [
        a for a in parser._actions if isinstance(a, argparse._SubParsersAction)
    ]
    helps = {c.dest: c.help for c in commands._choices_actions}
    for name, sub in commands.choices.items():
        lines += [f"## `maxconddiv {name}`", "", f"{helps.get(name, '')}.", ""]
        if name == "thought-experiment":
            buffer = io.StringIO()
            with contextlib.redirect_stdout(buffer):
                thought_experiment.main(["--help"], prog=f"{cli.PROG} {name}")
            lines += ["```text", buffer.getvalue().strip(), "```", ""]
            continue
        lines += _parser_section(sub, "###")
    _write(path, "\n".join(lines))


# ------------------------------------------------------------------ tutorials
def tutorial_sources(root: Path) -> list[Path]:
    """The tutorials: ``tutorials/NN_name.py`` (jupytext percent format)."""
    return sorted((root / "tutorials").glob("[0-9][0-9]_*.py"))


def tutorial_notebooks(root: Path, out: Path) -> list[str]:
    """Writes ``out/NN_name.ipynb`` for every tutorial; returns their names."""
    import jupytext
    import nbformat

    names = []
    for source in tutorial_sources(root):
        notebook = jupytext.read(source, fmt="py:percent")
        notebook.metadata["kernelspec"] = KERNELSPEC
        notebook.metadata.pop("jupytext", None)
        _write(out / f"{source.stem}.ipynb", nbformat.writes(notebook))
        names.append(source.stem)
    for stale in out.glob("*.ipynb"):
        if stale.stem not in names:
            stale.unlink()
    return names


def generate_all(docs: Path) -> None:
    """Everything above, into ``docs/_generated/``."""
    generated = docs / "_generated"
    if (generated / "api").exists():
        # modules can disappear: rewrite the API pages from scratch
        shutil.rmtree(generated / "api")
    api_pages(generated / "api")
    cli_page(generated / "cli.md")
    tutorial_notebooks(docs.parent, generated / "tutorials")
