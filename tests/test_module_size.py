"""No module of crispdrive grows past ~500 lines without saying why (docs/architecture.md "Layers"): a module longer
than MAX_LINES must carry, in its docstring, a paragraph beginning "Why one module of this length:". The test fails
on a long module without one, and on a reason left behind in a module that no longer needs it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "crispdrive"
MAX_LINES = 500
MARK = "Why one module of this length:"
MODULES = sorted(PKG.rglob("*.py"))


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def _reason(path: Path) -> str | None:
    doc = ast.get_docstring(ast.parse(path.read_text())) or ""
    at = doc.find(MARK)
    return None if at < 0 else doc[at + len(MARK):].strip().split("\n\n")[0]


@pytest.mark.parametrize("path", MODULES, ids=[str(p.relative_to(ROOT)) for p in MODULES])
def test_long_modules_say_why(path):
    n, reason = _lines(path), _reason(path)
    if n > MAX_LINES:
        assert reason, (f"{path.relative_to(ROOT)} has {n} lines (> {MAX_LINES}): split it, or write a paragraph "
                        f"'{MARK} ...' in its docstring")
        assert len(reason.split()) >= 10, f"{path.relative_to(ROOT)}: the reason is too short to be one: {reason!r}"
    else:
        assert reason is None, (f"{path.relative_to(ROOT)} has {n} lines (<= {MAX_LINES}) but still says why it is "
                                "long: drop the paragraph")


def test_the_check_reads_the_docstring_only(tmp_path):
    long_ = tmp_path / "m.py"
    long_.write_text('"""Doc.\n\n' + MARK + ' a reason of more than ten words that says why this stays together."""\n')
    assert _reason(long_).startswith("a reason")
    comment = tmp_path / "c.py"
    comment.write_text('"""Doc."""\n# ' + MARK + " in a comment, not the docstring\n")
    assert _reason(comment) is None
