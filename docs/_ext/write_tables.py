"""Write the documentation's generated tables into its pages as plain text, so that they read on GitHub too.

The tables (a backend's options, declared capabilities, problem support, status mapping and
inner-solver settings, and the shared status table) come from the row functions of
:mod:`ocp_docs_tables`, the same the Sphinx directives of :mod:`ocp_docs` render. Here they are
written between marker comments, as a ``list-table`` in a reStructuredText page::

    .. BEGIN GENERATED: ocp-options osqp-mpc
       (written by python docs/_ext/write_tables.py from the code: edit the code, not this table)

    .. list-table::
       ...

    .. END GENERATED: ocp-options osqp-mpc

and as a pipe table between ``<!-- BEGIN GENERATED: ... -->`` / ``<!-- END GENERATED: ... -->``
in a Markdown page. The kind after ``GENERATED:`` is the directive's name, followed by the
backend's name where the directive takes one.

Usage (from the repository root)::

    python docs/_ext/write_tables.py            # rewrite every generated block of docs/
    python docs/_ext/write_tables.py --check    # exit 1, naming the stale pages, where that would change one
    python docs/_ext/write_tables.py --convert docs/backends/new.rst  # directives -> generated blocks

``--check`` also fails where a page under ``docs/backends/`` still uses one of the directives
itself (GitHub shows nothing there). The output depends only on the code: no time stamps, the
numbers written as :func:`ocp_docs_tables.format_default` writes them, rows in the code's order
(problems sorted by name).
"""

from __future__ import annotations

import argparse
import re
import sys
import textwrap
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1]
ROOT = DOCS.parent
for _path in (str(ROOT), str(DOCS / "_ext")):
    if _path not in sys.path:
        sys.path.insert(0, _path)

import ocp_docs_tables as tables  # noqa: E402

__all__ = [
    "COMMAND",
    "KINDS",
    "Table",
    "make_table",
    "render_rst",
    "render_markdown",
    "rewrite",
    "convert",
    "pages",
    "stale_pages",
    "check",
    "write",
    "main",
]

#: How to regenerate the tables (what ``--check`` and the tests tell the reader to run).
COMMAND = "python docs/_ext/write_tables.py"

#: The pages whose generated tables must be committed text (no bare directive).
COMMITTED = DOCS / "backends"

#: A cell: its segments, each ``(text, literal)``; a literal segment is set as inline code.
Cell = tuple[tuple[str, bool], ...]

WRAP = 100  # reStructuredText lines are wrapped at this width (literal segments are never broken)


@dataclass(frozen=True)
class Table:
    """A generated table: its header, rows of cells and relative column widths."""

    header: tuple[str, ...]
    rows: tuple[tuple[Cell, ...], ...]
    widths: tuple[int, ...]


def _text(text: str) -> Cell:
    return ((text, False),)


def _code(text: str) -> Cell:
    return ((text, True),)


def _table(header: Sequence[str], rows: Iterable[Sequence[str]], literal: set[int], widths: Sequence[int]) -> Table:
    cells = tuple(tuple(_code(v) if i in literal else _text(v) for i, v in enumerate(row)) for row in rows)
    return Table(tuple(header), cells, tuple(widths))


def _options(name: str) -> Table:
    return _table(["option", "type", "default", "meaning"], tables.option_rows(name), {0, 1, 2}, [18, 16, 14, 52])


def _statuses(name: str | None) -> Table:
    rows = [(member, value, str(code), usable) for member, value, code, usable in tables.status_rows()]
    return _table(["Status", "value", "code", "usable (success)"], rows, {0, 1}, [25, 30, 10, 15])


def _status_mapping(name: str) -> Table:
    what, rows = tables.status_mapping_rows(name)
    return _table([what, "toolbox Status"], rows, {0, 1}, [50, 50])


def _capabilities(name: str) -> Table:
    rows = tuple(
        (((field, True), (f": {what}", False)), _text(declared))
        for field, what, declared in tables.capability_rows(name)
    )
    return Table(("what", "declared"), rows, (70, 30))


def _problem_support(name: str) -> Table:
    return _table(["problem", "check_problem's answer"], tables.support_rows(name), set(), [25, 75])


def _solver_defaults(name: str) -> Table:
    rows = []
    last = None
    for constant, when, option, value in tables.solver_settings_rows(name):
        first: Cell = ((constant, True), (f": {when}", False)) if constant != last else ()
        rows.append((first, _code(option), _code(value)))
        last = constant
    return Table(("set", "option", "value"), tuple(rows), (50, 30, 20))


#: Directive name -> (whether it takes a backend's name, the table it renders).
KINDS: dict[str, tuple[bool, Callable[..., Table]]] = {
    "ocp-options": (True, _options),
    "ocp-capabilities": (True, _capabilities),
    "ocp-problem-support": (True, _problem_support),
    "ocp-status-mapping": (True, _status_mapping),
    "ocp-solver-defaults": (True, _solver_defaults),
    "ocp-statuses": (False, _statuses),
}


def make_table(kind: str, name: str | None = None) -> Table:
    """The table of directive ``kind`` (for backend ``name`` where the directive takes one).

    Parameters
    ----------
    kind : str
        A directive name of :data:`KINDS`, e.g. ``"ocp-options"``.
    name : str or None
        The backend, for the kinds that take one; ``None`` for ``"ocp-statuses"``.

    Returns
    -------
    Table
        The header, rows and column widths.

    Raises
    ------
    ValueError
        For an unknown kind or backend, or a name given to a kind that takes none (or missing).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown generated table {kind!r}; known: {', '.join(sorted(KINDS))}")
    takes_name, build = KINDS[kind]
    if takes_name != (name is not None):
        raise ValueError(f"{kind} takes {'a backend name' if takes_name else 'no argument'}; got {name!r}")
    if name is not None and name not in tables.backend_names():
        raise ValueError(f"{kind}: no backend named {name!r} ({', '.join(tables.backend_names())})")
    return build(name)


# reStructuredText ------------------------------------------------------------------------------


def _rst_escape(text: str, first: bool = True) -> str:
    """Plain text as reStructuredText shows it as written: inline markup characters escaped.

    ``first``: the text starts a cell, where a list, field, option list or quote would begin.
    """
    text = re.sub(r"([\\*`|])", r"\\\1", text)
    text = re.sub(r"(?<=[\w\]])_(?=\W|$)", r"\\_", text)  # reference and footnote end-strings ("name_", "[1]_")
    text = text.replace("::", ":\\:")  # a paragraph ending with "::" expects a literal block
    if first and re.match(r"[-+*#:>(]|\w[.)]\s|\d+[.)]\s", text):
        text = "\\" + text
    return text


def _rst_literal_ok(text: str) -> bool:
    return bool(text) and text == text.strip() and "`" not in text


def _rst_cell(cell: Cell) -> str:
    """A cell as one line of reStructuredText; spaces inside inline literals are NUL (unbreakable)."""
    out = []
    for text, literal in cell:
        if literal and _rst_literal_ok(text):
            out.append("``" + text.replace(" ", "\0") + "``")
        else:
            out.append(_rst_escape(text, first=not out))
    return "".join(out)


def _marker(kind: str, name: str | None) -> str:
    return kind if name is None else f"{kind} {name}"


def render_rst(kind: str, name: str | None = None) -> str:
    """The generated block of ``kind`` (``name``) for a reStructuredText page, markers included, newline-ended."""
    table = make_table(kind, name)
    label = _marker(kind, name)
    lines = [
        f".. BEGIN GENERATED: {label}",
        f"   (written by {COMMAND} from the code: edit the code, not this table)",
        "",
        ".. list-table::",
        "   :header-rows: 1",
        "   :widths: " + " ".join(str(w) for w in table.widths),
        "   :class: ocp-generated",
        "",
    ]
    for row in ((_text(h) for h in table.header), *table.rows):
        for i, cell in enumerate(row):
            prefix = "   * - " if i == 0 else "     - "
            text = _rst_cell(cell)
            if not text:
                lines.append(prefix.rstrip())
                continue
            wrapped = textwrap.wrap(
                text,
                WRAP,
                initial_indent=prefix,
                subsequent_indent=" " * 7,
                break_long_words=False,
                break_on_hyphens=False,
            )
            lines += [line.replace("\0", " ") for line in wrapped]
    lines += ["", f".. END GENERATED: {label}", ""]
    return "\n".join(lines)


# Markdown ----------------------------------------------------------------------------------------


def _md_escape(text: str) -> str:
    text = re.sub(r"([\\`*<\[\]|])", r"\\\1", text)
    return re.sub(r"(?<!\w)_|_(?!\w)", r"\\_", text)


def _md_cell(cell: Cell) -> str:
    out = []
    for text, literal in cell:
        if literal and text:
            fence = "``" if "`" in text else "`"
            pad = " " if fence == "``" else ""
            out.append(fence + pad + text.replace("|", "\\|") + pad + fence)
        else:
            out.append(_md_escape(text))
    return "".join(out)


def render_markdown(kind: str, name: str | None = None) -> str:
    """The generated block of ``kind`` (``name``) for a Markdown (MyST) page: a pipe table, markers included."""
    table = make_table(kind, name)
    label = _marker(kind, name)
    lines = [
        f"<!-- BEGIN GENERATED: {label} (written by {COMMAND} from the code: edit the code, not this table) -->",
        "",
        "| " + " | ".join(_md_escape(h) for h in table.header) + " |",
        "|" + "|".join(" --- " for _ in table.header) + "|",
    ]
    for row in table.rows:
        lines.append("| " + " | ".join(_md_cell(c) for c in row) + " |")
    lines += ["", f"<!-- END GENERATED: {label} -->", ""]
    return "\n".join(lines)


# Pages -----------------------------------------------------------------------------------------

_BEGIN = {
    ".rst": re.compile(r"^\.\. BEGIN GENERATED: (?P<kind>[^\s(]\S*)(?: (?P<name>[^\s(]\S*))?.*\n", re.M),
    ".md": re.compile(r"^<!-- BEGIN GENERATED: (?P<kind>[^\s(]\S*)(?: (?P<name>[^\s(]\S*))?.*-->[ \t]*\n", re.M),
}
_END = {".rst": ".. END GENERATED: {}\n", ".md": "<!-- END GENERATED: {} -->\n"}
_DIRECTIVE = {
    ".rst": re.compile(r"^\.\. (?P<kind>ocp-[\w-]+)::(?: +(?P<name>\S+))?[ \t]*\n", re.M),
    ".md": re.compile(r"^```\{(?P<kind>ocp-[\w-]+)\}(?: +(?P<name>\S+))?[ \t]*\n```[ \t]*\n", re.M),
}
_RENDER = {".rst": render_rst, ".md": render_markdown}


@dataclass(frozen=True)
class _Block:
    kind: str
    name: str | None
    start: int
    end: int  # after the END marker's line

    @property
    def label(self) -> str:
        return _marker(self.kind, self.name)


def _blocks(text: str, suffix: str) -> list[_Block]:
    """The generated blocks of a page, in order.

    Raises
    ------
    ValueError
        Where a ``BEGIN GENERATED`` marker has no ``END GENERATED`` of the same kind and name
        before the next block begins.
    """
    found: list[_Block] = []
    for begin in _BEGIN[suffix].finditer(text):
        if found and begin.start() < found[-1].end:
            raise ValueError(f"a BEGIN GENERATED marker inside the block of {found[-1].label}")
        label = _marker(begin["kind"], begin["name"])
        end_line = _END[suffix].format(label)
        at = text.find("\n" + end_line, begin.end() - 1)
        nxt = _BEGIN[suffix].search(text, begin.end())
        if at < 0 or (nxt is not None and nxt.start() < at):
            raise ValueError(f"BEGIN GENERATED: {label} has no {end_line.strip()!r} after it")
        found.append(_Block(begin["kind"], begin["name"], begin.start(), at + 1 + len(end_line)))
    return found


def rewrite(text: str, suffix: str) -> str:
    """``text`` (a page's source) with every generated block written afresh from the code.

    Parameters
    ----------
    text : str
        The page's source.
    suffix : str
        ``".rst"`` or ``".md"``: which markers and which table syntax.

    Returns
    -------
    str
        The new source (the same where nothing is stale).

    Raises
    ------
    ValueError
        Where a ``BEGIN GENERATED`` marker has no matching ``END GENERATED``, or names an unknown
        table or backend.
    """
    out, end = [], 0
    for block in _blocks(text, suffix):
        out += [text[end : block.start], _RENDER[suffix](block.kind, block.name)]
        end = block.end
    return "".join(out) + text[end:]


def _bare_directives(text: str, suffix: str) -> list[re.Match[str]]:
    return [m for m in _DIRECTIVE[suffix].finditer(text) if m["kind"] in KINDS]


def convert(text: str, suffix: str) -> str:
    """``text`` with each bare generated-table directive (no options, no content) turned into a generated block."""
    out, end = [], 0
    for match in _bare_directives(text, suffix):
        out += [text[end : match.start()], _RENDER[suffix](match["kind"], match["name"])]
        end = match.end()
    return "".join(out) + text[end:]


def pages() -> list[Path]:
    """The documentation's source pages (``.rst`` and ``.md`` under ``docs/``, not generated ones), sorted."""
    skip = {"generated", "auto_tutorials"}
    found = []
    for path in sorted(DOCS.rglob("*")):
        parts = path.relative_to(DOCS).parts
        if path.suffix in _RENDER and path.is_file() and not (skip & set(parts)) and not parts[0].startswith("_"):
            found.append(path)
    return found


def _relative(path: Path) -> str:
    try:
        return path.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return str(path)


def stale_pages(paths: Iterable[Path] | None = None) -> dict[str, tuple[str, str]]:
    """Page (relative to the repository root) -> (why it is stale, the command that fixes it).

    Parameters
    ----------
    paths : iterable of Path, optional
        The pages to look at; :func:`pages` by default.

    Returns
    -------
    dict of str to (str, str)
        Empty where every generated block is what :func:`rewrite` writes and no page under
        ``docs/backends/`` uses a generated-table directive itself (``--convert`` turns it into
        a block).
    """
    stale = {}
    for path in pages() if paths is None else paths:
        text = path.read_text()
        page = _relative(path)
        reasons, command = [], COMMAND
        try:
            changed = [
                b.label
                for b in _blocks(text, path.suffix)
                if _RENDER[path.suffix](b.kind, b.name) != text[b.start : b.end]
            ]
            if changed:
                reasons.append("stale generated table(s) " + ", ".join(changed))
        except ValueError as exc:
            reasons.append(str(exc))
        if COMMITTED in path.resolve().parents:
            bare = [_marker(m["kind"], m["name"]) for m in _bare_directives(text, path.suffix)]
            if bare:
                reasons.append("directive(s) that GitHub does not show, where the table belongs: " + ", ".join(bare))
                command = f"{COMMAND} --convert {page}"
        if reasons:
            stale[page] = ("; ".join(reasons), command)
    return stale


def check(paths: Iterable[Path] | None = None) -> list[str]:
    """One line per stale page, saying what is stale and the command that regenerates it (empty: all current)."""
    return [f"{page}: {why}; regenerate with: {command}" for page, (why, command) in stale_pages(paths).items()]


def write(paths: Iterable[Path] | None = None, to_convert: Iterable[Path] = ()) -> list[str]:
    """Rewrite the generated blocks of ``paths`` (:func:`pages` by default), converting ``to_convert`` first.

    Returns
    -------
    list of str
        The pages changed, relative to the repository root.
    """
    targets = list(pages() if paths is None else paths)
    targets += [p for p in to_convert if p.resolve() not in {t.resolve() for t in targets}]
    converting = {p.resolve() for p in to_convert}
    changed = []
    for path in targets:
        text = path.read_text()
        new = convert(text, path.suffix) if path.resolve() in converting else text
        new = rewrite(new, path.suffix)
        if new != text:
            path.write_text(new)
            changed.append(_relative(path))
    return changed


def main(argv: Sequence[str] | None = None) -> int:
    """The command line (see the module's docstring); 0 where everything is (now) current, 1 otherwise."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--check", action="store_true", help="write nothing; exit 1 naming the stale pages")
    parser.add_argument(
        "--convert", nargs="+", type=Path, default=[], metavar="PAGE", help="turn the directives of PAGE into blocks"
    )
    args = parser.parse_args(argv)
    if args.check:
        problems = check()
        for line in problems:
            print(line, file=sys.stderr)
        return 1 if problems else 0
    for page in write(to_convert=args.convert):
        print(f"wrote {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
