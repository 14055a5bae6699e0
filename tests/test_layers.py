"""The package's layers point down, no module imports itself through others (no import cycle),
no module takes another's private names, and the package imports itself relatively.

Layers as in GLOMAP (scene, io, estimators, processors, controllers), lowest first; each may
import itself and what its row lists, never what is above it:

=================  =================================================================
``scene/``         nothing else of the package (view graph, tracks, image pairs, cameras)
``io/``            ``scene/`` (the reader reads; filters over what it read are processors)
``estimators/``    ``scene/``, ``io/``
``processors/``    ``scene/``, ``io/``, ``estimators/``
``evaluation/``    ``scene/`` only: it measures results beside the pipeline, and only the
                   top imports it
top                everything: ``controllers/``, ``report/``, ``cli.py``, ``__init__.py``,
                   ``__main__.py``
=================  =================================================================

``errors.py``, ``log.py`` and ``signals.py`` are utilities: anyone may import them, and they
import only each other.  Every import is checked, absolute (``gpsfm_colmap.x``) and relative
(``from ..x import``), at module level and inside functions; those under ``if TYPE_CHECKING:``
count too.

A private name (``_x``, not ``__x__``) is its module's own: no other module of the package, and
no script under ``scripts/``, imports it (``from .m import _x``) or reads it from a module it
imported (``m._x``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "gpsfm_colmap"
SCRIPTS = PACKAGE.parent / "scripts"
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


# --------------------------------------------------------------------------------------------
# Import cycles


def _module_of(parts: tuple[str, ...]) -> tuple[str, ...]:
    """The module an import target names: the deepest existing module or package among
    ``parts`` (``("estimators", "efns", "EFNSOptions")`` -> ``("estimators", "efns")``)."""
    for k in range(len(parts), 0, -1):
        head = PACKAGE.joinpath(*parts[:k])
        if head.with_suffix(".py").is_file() or (head / "__init__.py").is_file():
            return parts[:k]
    return ()


def _import_graph(texts: dict[tuple[str, ...], str] | None = None
                  ) -> dict[tuple[str, ...], set[tuple[str, ...]]]:
    """module -> the package's modules it imports (a package by its parts, as its
    ``__init__``); ``texts``: module parts -> source, instead of the package's files."""
    graph: dict[tuple[str, ...], set[tuple[str, ...]]] = {}
    sources = texts if texts is not None else {
        _parts(p): None for p in _modules()}
    for mod, text in sources.items():
        path = PACKAGE.joinpath(*mod).with_suffix(".py")
        if text is None and not path.is_file():
            path = PACKAGE.joinpath(*mod, "__init__.py")
        elif text is not None and (PACKAGE.joinpath(*mod) / "__init__.py").is_file():
            path = PACKAGE.joinpath(*mod, "__init__.py")
        def module(parts: tuple[str, ...]) -> tuple[str, ...]:
            return parts if texts is not None and parts in texts else _module_of(parts)

        targets = {module(dst) for _, dst, _ in _imports(path, text)}
        # ``from ..pkg import name``: the submodule ``pkg.name`` too, where there is one
        pkg = mod if path.name == "__init__.py" else mod[:-1]
        for node in ast.walk(ast.parse(path.read_text() if text is None else text)):
            if isinstance(node, ast.ImportFrom) and node.module and node.level > 0:
                base = pkg[:len(pkg) - (node.level - 1)] + tuple(node.module.split("."))
                for a in node.names:
                    sub = module(base + (a.name,))
                    if sub == base + (a.name,):
                        targets.add(sub)
        graph[mod] = {m for m in targets if m and m != mod}
    return graph


def _parts(path: Path) -> tuple[str, ...]:
    rel = path.relative_to(PACKAGE).with_suffix("").parts
    return rel[:-1] if rel[-1] == "__init__" else rel


def _cycles(graph: dict[tuple[str, ...], set[tuple[str, ...]]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), as dotted names."""
    index: dict = {}
    low: dict = {}
    stack: list = []
    on: set = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(".".join(w) or "gpsfm_colmap")
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle():
    cycles = _cycles(_import_graph())
    assert not cycles, "modules that import each other (directly or through others):\n" + \
        "\n".join(" <-> ".join(c) for c in cycles)


def test_a_cycle_is_found():
    """Mutation: two modules importing each other at run time (inside a function) and a
    longer loop are cycles; a one-way import is not."""
    texts = {("controllers", "a"): "from . import b\n",
             ("controllers", "b"): "def f():\n    from .a import x\n",
             ("controllers", "c"): "from .b import y\n",
             ("processors", "p"): "from ..processors import q\n",
             ("processors", "q"): "from ..processors import r\n",
             ("processors", "r"): "from .p import z\n"}
    assert sorted(_cycles(_import_graph(texts))) == [
        ["controllers.a", "controllers.b"],
        ["processors.p", "processors.q", "processors.r"]]
    del texts[("controllers", "b")], texts[("processors", "r")]
    assert _cycles(_import_graph(texts)) == []


# --------------------------------------------------------------------------------------------
# Private names


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _private_uses(path: Path, text: str | None = None, package: bool = True) -> list[str]:
    """``line: name`` of every private name ``path`` takes from another module of the package:
    imported by name, or read as an attribute of an imported package module."""
    text = path.read_text() if text is None else text
    tree = ast.parse(text, str(path))
    modules: set[str] = set()  # local names bound to the package's modules
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            ours = node.level > 0 or (node.module or "").split(".")[0] == "gpsfm_colmap"
            if not ours:
                continue
            for a in node.names:
                if _private(a.name):
                    out.append(f"{node.lineno}: {a.name}")
                modules.add(a.asname or a.name)  # (a module, or a name: both may be dotted)
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] == "gpsfm_colmap":
                    modules.add(a.asname or a.name.split(".")[0])
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _private(node.attr):
            base = node.value
            while isinstance(base, ast.Attribute):
                base = base.value
            if isinstance(base, ast.Name) and base.id in modules:
                out.append(f"{node.lineno}: {base.id}...{node.attr}")
    return out


def test_no_private_name_taken_across_modules():
    files = _modules() + sorted(SCRIPTS.rglob("*.py"))
    bad = [f"{p.relative_to(PACKAGE.parent)}:{use}" for p in files for use in _private_uses(p)]
    assert not bad, "private names taken from another module:\n" + "\n".join(bad)


def test_a_private_name_taken_is_found():
    """Mutation: a private name imported, or read through an imported module, is found;
    the module's own private names, dunders and other libraries' are not."""
    path = PACKAGE / "controllers" / "_probe_not_a_module.py"
    text = ("from ..estimators.efns import EFNSOptions, _rank2\n"
            "from .. import log\n"
            "from ..controllers import mapper as M\n"
            "import gpsfm_colmap.estimators.kernels\n"
            "import numpy as np\n"
            "def _mine():\n    return np._NoValue, log.__name__\n"
            "def f():\n    log._stderr_is_terminal = None\n    M._with_threads(1)\n"
            "    gpsfm_colmap.estimators.kernels._numba\n    _mine()\n")
    found = sorted(u.split(": ")[1] for u in _private_uses(path, text))
    assert found == ["M..._with_threads", "_rank2", "gpsfm_colmap..._numba",
                     "log..._stderr_is_terminal"]
