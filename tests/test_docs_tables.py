"""The documentation's generated tables are committed into its pages and current.

``docs/_ext/write_tables.py`` writes each backend's options, capabilities, problem support,
status mapping and inner-solver settings (and the shared status table) into the pages as plain
reStructuredText, between ``.. BEGIN GENERATED`` / ``.. END GENERATED`` comments, so that they
read on GitHub; this file fails when the code has changed a table and the page was not
regenerated, naming the page and the command. The rendering itself is checked on small texts
(escaping, the markers, Markdown pages), and a converted page is built by Sphinx with warnings
as errors (skipped where Sphinx is not installed).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
from conftest import sphinx_project

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_ext"))

import ocp_docs_tables as tables  # noqa: E402
import write_tables  # noqa: E402


def test_committed_tables_are_current() -> None:
    """Every generated block of docs/ is what the code gives now, and no backend page uses a bare directive."""
    stale = write_tables.check()
    assert not stale, "the docs' generated tables are stale:\n" + "\n".join(stale)


def test_every_backend_page_carries_its_tables_as_text() -> None:
    for name in tables.backend_names():
        text = (DOCS / "backends" / f"{name}.rst").read_text()
        for kind in ("ocp-options", "ocp-capabilities", "ocp-problem-support"):
            assert f".. BEGIN GENERATED: {kind} {name}\n" in text, f"{name}.rst has no generated {kind} table"
        if name in tables.STATUS_MAPPINGS:
            assert f".. BEGIN GENERATED: ocp-status-mapping {name}\n" in text
        if name in tables.SOLVER_SETTINGS:
            assert f".. BEGIN GENERATED: ocp-solver-defaults {name}\n" in text
        assert not re.search(r"^\.\. (ocp-[\w-]+|autodata)::", text, flags=re.M), (
            f"{name}.rst: a directive GitHub hides"
        )
    assert ".. BEGIN GENERATED: ocp-statuses\n" in (DOCS / "backends" / "index.rst").read_text()


def test_options_table_names_every_default() -> None:
    for name in tables.backend_names():
        block = write_tables.render_rst("ocp-options", name)
        for option, _, default, _ in tables.option_rows(name):
            assert default, (name, option)
            assert f"   * - ``{option}``\n" in block and f"     - ``{default}``\n" in block, (name, option)
    assert "     - ``'terminal'``\n" in write_tables.render_rst("ocp-options", "osqp-mpc")


def test_a_changed_table_is_named_with_the_command(tmp_path: Path) -> None:
    page = tmp_path / "lqr.rst"
    fresh = "Title\n=====\n\n" + write_tables.render_rst("ocp-options", "lqr") + "\nAfter.\n"
    page.write_text(fresh)
    assert write_tables.check([page]) == []
    page.write_text(fresh.replace("``'receding'``", "``'shrinking'``", 1))
    (line,) = write_tables.check([page])
    assert "lqr.rst" in line and "ocp-options lqr" in line and write_tables.COMMAND in line
    assert write_tables.write([page]) == [str(page)] and page.read_text() == fresh
    assert write_tables.write([page]) == []  # deterministic: a second run changes nothing


def test_markers_are_checked(tmp_path: Path) -> None:
    page = tmp_path / "x.rst"
    page.write_text(".. BEGIN GENERATED: ocp-options lqr\n\ntext\n")
    (line,) = write_tables.check([page])
    assert "END GENERATED" in line
    page.write_text(
        ".. BEGIN GENERATED: ocp-options no-such-backend\n\n.. END GENERATED: ocp-options no-such-backend\n"
    )
    assert "no-such-backend" in write_tables.check([page])[0]
    with pytest.raises(ValueError, match="takes no argument"):
        write_tables.make_table("ocp-statuses", "lqr")


def test_convert_turns_directives_into_blocks() -> None:
    text = "Intro:\n\n.. ocp-statuses::\n\nMore.\n\n.. ocp-options:: lqr\n"
    out = write_tables.convert(text, ".rst")
    assert ".. ocp-" not in out.replace(".. ocp-generated", "")
    assert (
        out.startswith("Intro:\n\n.. BEGIN GENERATED: ocp-statuses\n")
        and "\n.. END GENERATED: ocp-statuses\n\nMore." in out
    )
    assert write_tables.rewrite(out, ".rst") == out


def test_rst_escaping() -> None:
    cell = write_tables._rst_cell  # the escaping rule itself
    assert cell((("|H d|_inf and E|y_N|^2, a * b, `x`, name_ ok::", False),)) == (
        "\\|H d\\|_inf and E\\|y_N\\|^2, a \\* b, \\`x\\`, name\\_ ok:\\:"
    )
    assert cell((("- a dash", False),)) == "\\- a dash"
    assert cell((("field", True), (": what", False))) == "``field``: what"
    assert cell((("'a' | 'b'", True),)) == "``'a'\0|\0'b'``"  # spaces kept together when lines are wrapped


def test_markdown_pages(tmp_path: Path) -> None:
    block = write_tables.render_markdown("ocp-options", "osqp-mpc")
    assert block.startswith("<!-- BEGIN GENERATED: ocp-options osqp-mpc ")
    assert block.endswith("<!-- END GENERATED: ocp-options osqp-mpc -->\n")
    assert "| `initial_guess` | `'terminal' \\| 'hold' \\| 'rollout' \\| str \\| Callable` | `'terminal'` |" in block
    widths = {line.count("|") - line.count("\\|") for line in block.splitlines() if line.startswith("|")}
    assert widths == {5}  # every row has the four columns
    page = tmp_path / "x.md"
    page.write_text("# X\n\n```{ocp-options} lqr\n```\n\nAfter.\n")
    assert write_tables.write([], to_convert=[page]) == [str(page)]
    assert write_tables.check([page]) == []
    assert "<!-- END GENERATED: ocp-options lqr -->\n\nAfter." in page.read_text()


def test_converted_tables_build_without_warnings(tmp_path: Path) -> None:
    """Each kind of generated block, as reStructuredText, built by Sphinx with warnings as errors.

    The extension's ``ocp-solver-defaults`` directive, added with its table, is built beside them.
    """
    pytest.importorskip("sphinx", reason="sphinx is not installed (pip install -e '.[docs]')")
    from sphinx.cmd.build import build_main

    src = sphinx_project(tmp_path)
    parts = ["Tables", "======", "", write_tables.render_rst("ocp-statuses")]
    parts += [".. ocp-solver-defaults:: fatrop-ms", ""]  # the extension's directive of the same table
    for kind, (takes_name, _) in write_tables.KINDS.items():
        if not takes_name:
            continue
        names = {"ocp-status-mapping": tables.STATUS_MAPPINGS, "ocp-solver-defaults": tables.SOLVER_SETTINGS}.get(kind)
        for name in ["fbsde", "osqp-mpc"] if names is None else list(names)[:1]:
            parts += [write_tables.render_rst(kind, name)]
    (src / "index.rst").write_text("\n".join(parts))
    assert build_main(["-W", "-q", "-b", "html", str(src), str(tmp_path / "html")]) == 0
    html = " ".join((tmp_path / "html" / "index.html").read_text().split())
    assert "|H d|_inf" in html and "BEGIN GENERATED" not in html
    assert "IPOPT_WARM" in html and "FATROP_WARM" in html  # a written table, and the directive's


def test_the_docs_build_warns_on_a_stale_table(monkeypatch: pytest.MonkeyPatch) -> None:
    """``sphinx -W`` on docs/ fails where a table is stale: the extension warns at builder-inited."""
    pytest.importorskip("sphinx", reason="sphinx is not installed (pip install -e '.[docs]')")
    from types import SimpleNamespace

    import ocp_docs

    warned: list[str] = []
    monkeypatch.setattr(write_tables, "check", lambda: ["docs/backends/lqr.rst: stale"])
    monkeypatch.setattr(ocp_docs.logger, "warning", lambda fmt, *args: warned.append(fmt % args))
    app = SimpleNamespace(srcdir=str(DOCS), config=SimpleNamespace(ocp_docs_check_tables=True))
    ocp_docs._check_tables(app)
    assert warned == ["ocp_docs: docs/backends/lqr.rst: stale"]
    warned.clear()
    ocp_docs._check_tables(SimpleNamespace(srcdir="/elsewhere", config=app.config))  # another project: no check
    assert warned == []
