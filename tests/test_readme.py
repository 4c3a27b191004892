"""Every ```python block of README.md runs as written, on its own, and prints what its comments say.

Each block runs in a fresh interpreter, in a temporary folder (files it writes land there), with
the repository root on ``PYTHONPATH``. ``print`` is wrapped only to note which line printed what.

A comment next to a ``print(...)`` is checked item by item (items split at top-level commas):
an item that is a Python literal (``0.0``, ``None``, ``(35, 2)``, ``'text'``) or a single word or
dotted name (``solved``) must appear as a whole token in what that line printed; any other item
(``cost of the plan``) describes a value and is not checked.
"""

from __future__ import annotations

import ast
import io
import json
import os
import re
import subprocess
import sys
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

# Runs the block file argv[1] as __main__ and appends {"line", "text"} per print of the block to argv[2].
_BOOTSTRAP = """
import builtins, io, json, runpy, sys
block, record = sys.argv[1], sys.argv[2]
del sys.argv[1:]
_print = builtins.print
def print(*args, sep=" ", end="\\n", file=None, flush=False):
    _print(*args, sep=sep, end=end, file=file, flush=flush)
    frame = sys._getframe(1)
    if frame.f_code.co_filename == block and file in (None, sys.stdout):
        buf = io.StringIO()
        _print(*args, sep=sep, end="", file=buf)
        with open(record, "a") as f:
            f.write(json.dumps({"line": frame.f_lineno, "text": buf.getvalue()}) + "\\n")
builtins.print = print
runpy.run_path(block, run_name="__main__")
"""


def readme_blocks() -> list[tuple[int, str]]:
    """``(line of the opening fence, code)`` of every ```python block of README.md."""
    blocks, current, start = [], None, 0
    for number, line in enumerate(README.read_text().splitlines(), start=1):
        if current is None and line.strip() == "```python":
            current, start = [], number
        elif current is not None and line.strip() == "```":
            blocks.append((start, "\n".join(current) + "\n"))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def split_items(comment: str) -> list[str]:
    """Split a comment at commas outside brackets and quotes."""
    items, depth, quote, part = [], 0, None, ""
    for ch in comment:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(part.strip())
            part = ""
            continue
        part += ch
    items.append(part.strip())
    return [item for item in items if item]


def checked_items(comment: str) -> list[str]:
    """The items of a comment that must appear in the printed text, as they would print."""
    out = []
    for item in split_items(comment):
        try:
            out.append(str(ast.literal_eval(item)))
        except (ValueError, SyntaxError):
            if re.fullmatch(r"[A-Za-z_][\w.]*", item):
                out.append(item)
    return out


def print_comments(code: str) -> dict[int, str]:
    """``{line: comment}`` for each ``print(...)`` statement with a comment on its last line."""
    comments = {
        tok.start[0]: tok.string.lstrip("#").strip()
        for tok in tokenize.generate_tokens(io.StringIO(code).readline)
        if tok.type == tokenize.COMMENT
    }
    found = {}
    for node in ast.walk(ast.parse(code)):
        if (
            isinstance(node, ast.Expr)
            and isinstance(node.value, ast.Call)
            and isinstance(node.value.func, ast.Name)
            and node.value.func.id == "print"
            and node.end_lineno in comments
        ):
            found[node.lineno] = comments[node.end_lineno]
    return found


def test_comment_items() -> None:
    assert split_items("solved, cost of the plan, (35, 2)") == ["solved", "cost of the plan", "(35, 2)"]
    assert checked_items("solved, cost of the plan, (35, 2)") == ["solved", "(35, 2)"]
    assert checked_items("0.0, None, seconds per call, 'a, b'") == ["0.0", "None", "a, b"]
    assert print_comments("x = 1  # not a print\nprint(x)  # 1\nprint(x)\n") == {2: "1"}


def test_readme_has_python_blocks() -> None:
    codes = [code for _, code in readme_blocks()]
    assert len(codes) >= 3
    assert any("ot.simulate(" in code for code in codes) and any('"fbsde"' in code for code in codes)


@pytest.mark.parametrize(("start", "code"), readme_blocks(), ids=[f"line{n}" for n, _ in readme_blocks()])
def test_readme_block_runs(start: int, code: str, tmp_path: Path) -> None:
    block = tmp_path / "readme_block.py"
    block.write_text(code)
    record = tmp_path / "prints.jsonl"
    env = dict(os.environ, MPLBACKEND="Agg")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p])
    done = subprocess.run(
        [sys.executable, "-c", _BOOTSTRAP, str(block), str(record)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, (
        f"README.md block at line {start} failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    )
    printed: dict[int, list[str]] = {}
    if record.exists():
        for row in map(json.loads, record.read_text().splitlines()):
            printed.setdefault(row["line"], []).append(row["text"])
    for line, comment in print_comments(code).items():
        where = f"README.md line {start + line}"
        assert line in printed, f"{where}: the print never ran"
        text = "\n".join(printed[line])
        for item in checked_items(comment):
            pattern = r"(?<![\w.])" + re.escape(item) + r"(?![\w.])"
            assert re.search(pattern, text), f"{where}: the comment says {item!r}, but it printed {text!r}"
