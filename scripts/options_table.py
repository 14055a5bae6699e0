#!/usr/bin/env python
"""Print the options of ``gpsfm-colmap`` as Markdown tables (docs/options.md).

    python scripts/options_table.py mapper     # the command line of a subcommand
    python scripts/options_table.py python     # MapperOptions and its nested dataclasses

The Python tables come from the dataclasses themselves: each field's default (in the mapper's
configuration, which differs from a stage's own default where the mapper says so) and the
comment above or beside it in the source.
"""

import argparse
import dataclasses
import inspect
import re
import sys

from gpsfm_colmap.cli import build_parser
from gpsfm_colmap.controllers.mapper import MapperOptions


def cli_table(name: str) -> None:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    print("| option | default | meaning |")
    print("|---|---|---|")
    for a in sub.choices[name]._actions:
        if isinstance(a, argparse._HelpAction):
            continue
        if a.required:
            default = "required"
        elif isinstance(a, argparse._StoreTrueAction):
            default = "off"
        elif a.default is None:
            default = "–"
        else:
            default = f"`{a.default}`"
        print(f"| `{', '.join(a.option_strings)}` | {default} | {a.help} |")


def field_comments(cls) -> dict[str, str]:
    """field name -> the comment block above it (``#:`` or ``#``) or beside it."""
    out: dict[str, str] = {}
    block: list[str] = []
    for line in inspect.getsource(cls).splitlines()[1:]:
        stripped = line.strip()
        if stripped.startswith("#"):
            block.append(re.sub(r"^#:?\s?", "", stripped))
            continue
        m = re.match(r"(\w+)\s*:\s*[^=]+(=.*)?$", stripped)
        if m and not stripped.startswith(("def ", "@", "return")):
            text = " ".join(block)
            inline = re.search(r"\s#\s*(.*)$", stripped)
            if inline and not text:
                text = inline.group(1)
            out[m.group(1)] = text.strip()
        block = []
    return out


def fmt(value) -> str:
    if dataclasses.is_dataclass(value):
        return f"`{type(value).__name__}`"
    text = repr(value)
    if isinstance(value, float):
        text = f"{value:g}"
    return f"`{text}`".replace("|", "\\|")


def python_tables(obj, path: str = "options") -> None:
    cls = type(obj)
    print(f"### `{path}`: `{cls.__name__}` (`{cls.__module__}`)\n")
    doc = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
    if doc:
        print(doc + "\n")
    print("| field | default | meaning |")
    print("|---|---|---|")
    comments = field_comments(cls)
    nested = []
    for f in dataclasses.fields(cls):
        value = getattr(obj, f.name)
        text = comments.get(f.name, "").replace("|", "\\|")
        if dataclasses.is_dataclass(value):
            text = (text + " (below)").strip()
            nested.append((f.name, value))
        print(f"| `{f.name}` | {fmt(value)} | {text} |")
    print()
    for name, value in nested:
        python_tables(value, f"{path}.{name}")


def main() -> None:
    name = sys.argv[1] if len(sys.argv) > 1 else "mapper"
    if name == "python":
        python_tables(MapperOptions())
    else:
        cli_table(name)


if __name__ == "__main__":
    main()
