"""Every Python block of README.md and of the docs pages its longer examples moved to runs as written.

The files are README.md, ``docs/getting-started.md`` and ``docs/backends/fbsde.rst`` (```python
fences in Markdown, ``.. code-block:: python`` in reStructuredText). Each block runs on its own in
a fresh interpreter, in a temporary folder (files it writes land there), with the repository root
on ``PYTHONPATH``, and prints what its comments say. ``print`` is wrapped only to note which line
printed what.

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
GETTING_STARTED = ROOT / "docs" / "getting-started.md"
FBSDE_PAGE = ROOT / "docs" / "backends" / "fbsde.rst"
EXAMPLE_FILES = (README, GETTING_STARTED, FBSDE_PAGE)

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


def markdown_blocks(path: Path) -> list[tuple[int, str]]:
    """``(line before the first code line, code)`` of every ```python block of a Markdown file."""
    blocks, current, start = [], None, 0
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if current is None and line.strip() == "```python":
            current, start = [], number
        elif current is not None and line.strip() == "```":
            blocks.append((start, "\n".join(current) + "\n"))
            current = None
        elif current is not None:
            current.append(line)
    return blocks


def rst_blocks(path: Path) -> list[tuple[int, str]]:
    """``(line before the first code line, code)`` of every ``.. code-block:: python`` of a reST file."""
    lines = path.read_text().splitlines()
    blocks, i = [], 0
    while i < len(lines):
        if lines[i].strip() not in (".. code-block:: python", ".. code:: python"):
            i += 1
            continue
        i += 1
        while i < len(lines) and (not lines[i].strip() or lines[i].strip().startswith(":")):
            i += 1  # the directive's options and the blank line before the code
        first = i
        indent = len(lines[i]) - len(lines[i].lstrip()) if i < len(lines) else 0
        assert indent > 0, f"{path.name} line {i + 1}: a code-block without indented code"
        while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) >= indent):
            i += 1
        code = [line[indent:] for line in lines[first:i]]
        while code and not code[-1].strip():
            code.pop()
        blocks.append((first, "\n".join(code) + "\n"))
    return blocks


def python_blocks(path: Path) -> list[tuple[int, str]]:
    return rst_blocks(path) if path.suffix == ".rst" else markdown_blocks(path)


def readme_blocks() -> list[tuple[str, int, str]]:
    """``(file name, line before the first code line, code)`` of every Python block of EXAMPLE_FILES.

    A block repeated word for word in a later file (the README's example on the getting-started page) runs once.
    """
    found, seen = [], set()
    for path in EXAMPLE_FILES:
        for start, code in python_blocks(path):
            if code not in seen:
                seen.add(code)
                found.append((path.name, start, code))
    return found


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


def test_rst_blocks(tmp_path: Path) -> None:
    page = tmp_path / "page.rst"
    page.write_text("Title\n=====\n\n.. code-block:: python\n\n    x = 1\n\n    print(x)  # 1\n\nText.\n")
    assert rst_blocks(page) == [(5, "x = 1\n\nprint(x)  # 1\n")]


def test_readme_has_python_blocks() -> None:
    readme = [code for _, code in python_blocks(README)]
    assert readme and any("ot.simulate(" in code for code in readme)  # the README's one example
    # The README's other examples moved to the docs pages and still run here.
    assert any("ot.OCP(" in code for _, code in python_blocks(GETTING_STARTED))
    assert any('"fbsde"' in code for _, code in python_blocks(FBSDE_PAGE))
    assert len(readme_blocks()) >= 3


@pytest.mark.parametrize(
    ("name", "start", "code"), readme_blocks(), ids=[f"{name}-line{n + 1}" for name, n, _ in readme_blocks()]
)
def test_readme_block_runs(name: str, start: int, code: str, tmp_path: Path) -> None:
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
        f"{name} block at line {start + 1} failed:\n{done.stdout[-2000:]}\n{done.stderr[-4000:]}"
    )
    printed: dict[int, list[str]] = {}
    if record.exists():
        for row in map(json.loads, record.read_text().splitlines()):
            printed.setdefault(row["line"], []).append(row["text"])
    for line, comment in print_comments(code).items():
        where = f"{name} line {start + line}"
        assert line in printed, f"{where}: the print never ran"
        text = "\n".join(printed[line])
        for item in checked_items(comment):
            pattern = r"(?<![\w.])" + re.escape(item) + r"(?![\w.])"
            assert re.search(pattern, text), f"{where}: the comment says {item!r}, but it printed {text!r}"
