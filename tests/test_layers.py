"""The package's layers point down, and the package imports itself relatively.

Layers as in GLOMAP (scene, io, estimators, processors, controllers), lowest first; each may
import itself and what its row lists, never what is above it:

=================  =================================================================
``scene/``         nothing else of the package (view graph, tracks, image pairs, cameras)
``io/``            ``scene/`` (the reader reads; filters over what it read are processors)
``estimators/``    ``scene/``, ``io/``
``processors/``    ``scene/``, ``io/``, ``estimators/``
``evaluation.py``  ``scene/`` only: it measures results beside the pipeline, and only the
                   top imports it
top                everything: ``controllers/``, ``report.py``, ``cli.py``, ``__init__.py``,
                   ``__main__.py``
=================  =================================================================

``errors.py``, ``log.py`` and ``signals.py`` are utilities: anyone may import them, and they
import only each other.  Every import is checked, absolute (``gpsfm_colmap.x``) and relative
(``from ..x import``), at module level and inside functions.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "gpsfm_colmap"
UTILITIES = {"errors", "log", "signals"}
TOP = {"controllers", "report", "cli", "__init__", "__main__"}
#: layer -> the other layers it may import (itself and the utilities always).
ALLOWED: dict[str, set[str]] = {
    "scene": set(),
    "io": {"scene"},
    "estimators": {"scene", "io"},
    "processors": {"scene", "io", "estimators"},
    "evaluation": {"scene"},
}


def _modules() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _layer(parts: tuple[str, ...]) -> str:
    """The layer of a module given by its path inside the package: ('io', 'database')."""
    return parts[0] if parts else "__init__"


def _imports(path: Path, text: str | None = None) -> list[tuple[int, tuple[str, ...], bool]]:
    """(line, target module inside the package as parts, is_relative) of every import of the
    package in ``path`` (or in ``text`` read as that module); other imports are left out."""
    rel = path.relative_to(PACKAGE).with_suffix("").parts
    pkg = rel[:-1]  # the package the module is in
    if rel[-1] == "__init__":
        rel = pkg
    out = []
    text = path.read_text() if text is None else text
    for node in ast.walk(ast.parse(text, str(path))):
        if isinstance(node, ast.Import):
            for a in node.names:
                parts = tuple(a.name.split("."))
                if parts[0] == "gpsfm_colmap":
                    out.append((node.lineno, parts[1:], False))
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0:
                parts = tuple((node.module or "").split("."))
                if parts[0] != "gpsfm_colmap":
                    continue
                base, relative = parts[1:], False
            else:
                up = node.level - 1
                if up > len(pkg):
                    raise AssertionError(f"{path}:{node.lineno}: relative import beyond the "
                                         "package")
                base = pkg[:len(pkg) - up] + (tuple(node.module.split(".")) if node.module
                                              else ())
                relative = True
            if node.module is None or not base:
                # from . import x, y (or from gpsfm_colmap import x): each name is a module of
                # that package, or a name in its __init__
                out.extend((node.lineno, base + (a.name,), relative) for a in node.names)
            else:
                out.append((node.lineno, base, relative))
    return out


def _violation(src: tuple[str, ...], dst: tuple[str, ...]) -> str | None:
    s, d = _layer(src), _layer(dst)
    if s in UTILITIES:
        return None if d in UTILITIES else f"the utility {s}.py imports {d}"
    if d in UTILITIES or s == d or s in TOP:
        return None
    if d not in ALLOWED.get(s, set()):
        return f"{s} imports {d}, which is not below it"
    return None


def test_layers_point_down():
    bad = []
    for path in _modules():
        src = path.relative_to(PACKAGE).with_suffix("").parts
        for line, dst, _ in _imports(path):
            why = _violation(src, dst)
            if why:
                bad.append(f"{path.relative_to(PACKAGE.parent)}:{line}: {why} "
                           f"({'.'.join(dst)})")
    assert not bad, "imports that point up:\n" + "\n".join(bad)


def test_package_imports_itself_relatively():
    bad = [f"{path.relative_to(PACKAGE.parent)}:{line}: gpsfm_colmap.{'.'.join(dst)}"
           for path in _modules() for line, dst, relative in _imports(path) if not relative]
    assert not bad, "absolute imports of the package (use relative ones):\n" + "\n".join(bad)


@pytest.mark.parametrize("src, dst, ok", [
    (("scene", "tracks"), ("io", "database"), False),
    (("io", "database"), ("estimators", "efns"), False),
    (("io", "database"), ("scene", "image_pair"), True),
    (("processors", "pair_filter"), ("estimators", "efns"), True),
    (("estimators", "efns"), ("processors", "pair_filter"), False),
    (("evaluation",), ("scene", "camera"), True),
    (("evaluation",), ("estimators", "efns"), False),
    (("processors", "pair_filter"), ("evaluation",), False),
    (("report",), ("evaluation",), True),
    (("controllers", "mapper"), ("processors", "pair_filter"), True),
    (("log",), ("errors",), True),
    (("errors",), ("scene", "nview"), False),
    (("scene", "nview"), ("errors",), True),
])
def test_the_rule_itself(src, dst, ok):
    assert (_violation(src, dst) is None) == ok


def test_imports_are_found():
    """Relative, absolute and function-level imports all reach the checker."""
    text = ("from ..io.database import Pair\nimport gpsfm_colmap.log\n"
            "def f():\n    from ..estimators import efns\n    from . import tracks\n")
    path = PACKAGE / "scene" / "_probe_not_a_module.py"
    found = [(dst, relative) for _, dst, relative in _imports(path, text)]
    assert found == [(("io", "database"), True), (("log",), False), (("estimators",), True),
                     (("scene", "tracks"), True)]
