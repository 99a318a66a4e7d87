"""MkDocs hooks: the reference pages' tables, made from the code at build time, so that
they cannot drift from it. A page asks for one with a line `<!-- reference: NAME -->`."""

from __future__ import annotations

import argparse
import re
import shutil
import tomllib
import typing
from pathlib import Path

MARK = re.compile(r"^<!-- reference: ([a-z-]+) -->$", re.M)


def _cli() -> str:
    from coopcruise.tools.cli import build_parser

    parser = build_parser()
    parser.prog = "coopcruise"
    out = ["```text", parser.format_help().rstrip(), "```"]
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        p.prog = f"coopcruise {name}"
        out += [f"## `coopcruise {name}`", "", "```text", p.format_help().rstrip(), "```", ""]
    return "\n".join(out)


def _type(annotation) -> str:
    text = getattr(annotation, "__name__", None) if not typing.get_args(annotation) else None
    text = text or str(annotation).replace("typing.", "")
    return re.sub(r"coopcruise\.scenarios\.\w+\.", "", text).replace("|", "\\|")


def _fields(model, prefix: str, rows: list) -> None:
    from pydantic import BaseModel

    for name, f in model.model_fields.items():
        path = f"{prefix}{name}"
        inner = [a for a in (typing.get_args(f.annotation) or (f.annotation,)) if isinstance(a, type)
                 and issubclass(a, BaseModel)]
        if inner and f.annotation in inner:  # a section: its fields, one row each
            _fields(inner[0], f"{path}.", rows)
            continue
        if inner and typing.get_origin(f.annotation) is tuple:  # a list of sections: by index
            rows.append(f"| `{path}` | list of {inner[0].__name__} | | {f.description or ''} |")
            _fields(inner[0], f"{path}.N.", rows)
            continue
        default = "" if f.is_required() else repr(f.get_default(call_default_factory=True))
        rows.append(f"| `{path}` | {_type(f.annotation)} | {default.replace('|', chr(92) + '|')} | "
                    f"{(f.description or '').replace('|', chr(92) + '|')} |")


def _scenario() -> str:
    from coopcruise.scenarios.schema import Scenario

    rows = ["| field | type | default | meaning |", "| --- | --- | --- | --- |"]
    _fields(Scenario, "", rows)
    return "\n".join(rows)


def _environment() -> str:
    from coopcruise.settings import table

    return table()


def _messages() -> str:
    from coopcruise.bus.wire import messages, topics

    out = []
    for _, model in topics._KINDS:
        doc = (model.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
        out += [f"## {model.__name__}", "", doc, "", "| field | type | meaning |", "| --- | --- | --- |"]
        for name, f in model.model_fields.items():
            out.append(f"| `{name}` | {_type(f.annotation)} | {(f.description or '').replace('|', chr(92) + '|')} |")
        out.append("")
    head = (messages.__doc__ or "").split("\n\n", 1)[1]
    return head.strip() + "\n\n" + "\n".join(out)


def _metrics() -> str:
    from coopcruise.tools import metrics

    return (metrics.__doc__ or "").split("\n\n", 1)[1].strip()


TABLES = {"cli": _cli, "scenario": _scenario, "environment": _environment, "messages": _messages,
          "metrics": _metrics}


def _package_tree() -> None:
    """The package as it installs (pyproject's package-dir: `coopcruise.agents` is the
    folder agents/, ...), as a tree of links under build/docs-tree, where mkdocs.yml
    sends mkdocstrings for the sources. Made when MkDocs loads this file, before any
    plug-in reads its configuration."""
    root = Path(__file__).resolve().parent.parent
    folders = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]
    tree = root / "build" / "docs-tree"
    shutil.rmtree(tree, ignore_errors=True)
    for pkg, folder in folders.items():
        dest = tree.joinpath(*pkg.split("."))
        dest.mkdir(parents=True, exist_ok=True)
        for f in (root / folder).glob("*.py"):
            (dest / f.name).symlink_to(f)


_package_tree()


def on_page_markdown(markdown: str, page, config, files) -> str:
    return MARK.sub(lambda m: TABLES[m.group(1)](), markdown)
