"""The user documentation: docs/options.md lists the options the code has (its tables are
printed by a script), and no user page or option comment reads as a journal."""

from __future__ import annotations

import ast
import dataclasses
import io
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("what", ["mapper", "python"])
def test_options_doc_matches_the_code(what):
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "options_table.py"), what],
                         capture_output=True, text=True, check=True).stdout
    doc = (ROOT / "docs" / "options.md").read_text()
    missing = [line for line in out.splitlines() if line.startswith("| `") and line not in doc]
    assert not missing, ("docs/options.md is out of date; regenerate it with "
                         f"scripts/options_table.py {what}. First differing row: {missing[0]}")


# A user page explains the method, the options and today's figures; the history is in git.
USER_PAGES = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
ISO_DATE = re.compile(r"\b20\d\d-\d\d-\d\d\b")
SESSION = re.compile(r"\b(?:session \d+|this session)\b", re.IGNORECASE)
#: A commit hash: a whole word of 7 to 40 lowercase hex digits with at least one digit and one
#: letter (a hex constant such as 0x7fffffff is one word with its "x", so it is not one).
COMMIT = re.compile(r"(?<![\w-])(?=[0-9a-f]*[0-9])(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}(?![\w-])")


def journal_markers(text: str) -> list[str]:
    """The journal markers in ``text``: ISO dates, "session N", commit hashes."""
    return ISO_DATE.findall(text) + SESSION.findall(text) + COMMIT.findall(text)


def test_journal_markers_are_recognised():
    assert journal_markers("**2026-12-20, the BA compiled** (session 14, commit 4241c92)") == [
        "2026-12-20", "session 14", "4241c92"]
    assert journal_markers("on e875491, then d6c0cd8d6c0cd8d6c0cd8d6c0cd8d6c0cd8d6c0c.") == [
        "e875491", "d6c0cd8d6c0cd8d6c0cd8d6c0cd8d6c0cd8d6c0c"]
    # not hashes: hex constants, decimal numbers, words of hex letters, floats, names, sha256
    assert journal_markers("0x7fffffff 2147483647 deadbeef 1e-10 3.5e-8 12345678 castle-P30 "
                           "cafe1234-beef " + "ab12" * 16) == []


@pytest.mark.parametrize("page", USER_PAGES, ids=lambda p: p.name)
def test_user_pages_do_not_read_as_a_journal(page):
    """No dated diary sections, session numbers or commit hashes on a user page: it gives
    the method, the options and today's figures with the command that reproduces them."""
    lines = [f"{page.name}:{k}: {m}" for k, line in enumerate(page.read_text().splitlines(), 1)
             for m in journal_markers(line)]
    assert not lines, ("a user page reads as a journal (the history is in git; give the rule, "
                       "today's figure and its command): " + "; ".join(lines))


def option_texts() -> dict[str, list[str]]:
    """``path:Class`` -> the comments and strings (docstrings) of every class of the package
    whose name ends in ``Options``, read from the source."""
    out: dict[str, list[str]] = {}
    for path in sorted((ROOT / "gpsfm_colmap").rglob("*.py")):
        text = path.read_text()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef) and node.name.endswith("Options"):
                source = ast.get_source_segment(text, node, padded=True) or ""
                tokens = tokenize.generate_tokens(io.StringIO(source).readline)
                out[f"{path.relative_to(ROOT)}:{node.name}"] = [
                    t.string for t in tokens if t.type in (tokenize.COMMENT, tokenize.STRING)]
    return out


def diary(text: str) -> list[str]:
    return journal_markers(text) + re.findall(r"\bsessions?\b", text, re.IGNORECASE)


def test_options_docstrings_give_the_rule_not_the_diary():
    """Every *Options field's comment (and the class's docstring) states what the field does and
    why, with no dates, sessions or commit hashes (scripts/options_table.py prints them into
    docs/options.md)."""
    classes = option_texts()
    assert {"MapperOptions", "MetricBAOptions", "ClusterMergeOptions"} <= {
        n.split(":")[1] for n in classes}, sorted(classes)
    bad = [f"{name}: {m}" for name, texts in classes.items() for t in texts for m in diary(t)]
    # the same through the script's extraction, from the classes the mapper nests
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        import options_table
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    from gpsfm_colmap.controllers.mapper import MapperOptions

    todo, seen = [MapperOptions()], set()
    while todo:
        obj = todo.pop()
        if type(obj) in seen:
            continue
        seen.add(type(obj))
        bad += [f"{type(obj).__name__}.{field}: {m}"
                for field, text in options_table.field_comments(type(obj)).items()
                for m in diary(text)]
        todo += [v for v in vars(obj).values() if dataclasses.is_dataclass(v)]
    assert len(seen) > 10, seen
    assert not bad, "an option's comment carries a diary: " + "; ".join(bad)
