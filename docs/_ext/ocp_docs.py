"""Sphinx extension of the toolbox's documentation: tables generated from the code, and the paper's run.

Directives (usable from reStructuredText and MyST pages; they build docutils nodes
directly, so the page's markup language does not matter):

``ocp-options NAME``
    Every option of backend ``NAME`` with its type, default and meaning, from its options
    class (:func:`ocp_docs_tables.option_rows`).
``ocp-statuses``
    The shared :class:`ocp_toolbox.Status` table.
``ocp-status-mapping NAME``
    Backend ``NAME``'s table from its inner solver's outcomes to :class:`ocp_toolbox.Status`.
``ocp-capabilities NAME``
    What backend ``NAME`` declares it takes and does (its ``capabilities``, one row per field of
    :class:`ocp_toolbox.contract.capabilities.Capabilities`).
``ocp-problem-support NAME``
    Whether backend ``NAME`` takes each registered problem, with its refusal message.
``ocp-solver-defaults NAME``
    The inner solver's options backend ``NAME`` sets itself (``solver_options`` override them).

The backend pages do not use these directives: they carry the same tables as committed text
between ``.. BEGIN GENERATED`` / ``.. END GENERATED`` comments, written by
``python docs/_ext/write_tables.py`` (:mod:`write_tables`), so that they read on GitHub too. At
``builder-inited`` the extension checks that those tables are current and warns (an error
under ``-W``) where one is stale, naming the command (``ocp_docs_check_tables = False`` skips it).

At ``builder-inited`` the extension runs ``ocp-toolbox reproduce --out generated/reproduce``
(about 15 s; ``ocp_docs_reproduce = False`` or ``OCP_DOCS_REUSE_REPRODUCTION=1`` with an
earlier run present skips it) and writes ``generated/paper_claims.md``, which the paper
page includes.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import ocp_docs_tables as tables
from docutils import nodes
from sphinx.application import Sphinx
from sphinx.errors import ExtensionError
from sphinx.util import logging
from sphinx.util.docutils import SphinxDirective

logger = logging.getLogger(__name__)


def _cell(content: str | list[nodes.Node], literal: bool = False) -> nodes.entry:
    """A table cell: text, text set as inline code, or the given inline nodes."""
    entry = nodes.entry()
    para = nodes.paragraph()
    if isinstance(content, list):
        para += content
    else:
        para += nodes.literal(content, content) if literal else nodes.Text(content)
    entry += para
    return entry


def table_node(header: list[str], rows: list[tuple[Any, ...]], literal: set[int], widths: list[int]) -> nodes.table:
    """A docutils table; the columns in ``literal`` are set as inline code, a list of nodes as it is."""
    table = nodes.table(classes=["ocp-generated"])
    group = nodes.tgroup(cols=len(header))
    table += group
    for width in widths:
        group += nodes.colspec(colwidth=width)
    head = nodes.thead()
    group += head
    row = nodes.row()
    for name in header:
        row += _cell(name)
    head += row
    body = nodes.tbody()
    group += body
    for values in rows:
        row = nodes.row()
        for i, value in enumerate(values):
            row += _cell(value if isinstance(value, list) else str(value), i in literal)
        body += row
    return table


def options_table(name: str) -> nodes.table:
    """The options table of backend ``name``."""
    return table_node(["option", "type", "default", "meaning"], tables.option_rows(name), {0, 1, 2}, [18, 16, 14, 52])


class _Directive(SphinxDirective):
    has_content = False
    optional_arguments = 0
    required_arguments = 0

    def _name(self) -> str:
        name = self.arguments[0]
        if name not in tables.backend_names():
            raise self.error(f"{self.name}: no backend named {name!r} here ({', '.join(tables.backend_names())})")
        return name


class OptionsDirective(_Directive):
    """``.. ocp-options:: NAME``."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        return [options_table(self._name())]


class StatusesDirective(_Directive):
    """``.. ocp-statuses::``."""

    def run(self) -> list[nodes.Node]:
        return [
            table_node(["Status", "value", "code", "usable (success)"], tables.status_rows(), {0, 1}, [25, 30, 10, 15])
        ]


class StatusMappingDirective(_Directive):
    """``.. ocp-status-mapping:: NAME``."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        what, rows = tables.status_mapping_rows(self._name())
        return [table_node([what, "toolbox Status"], rows, {0, 1}, [50, 50])]


def capabilities_table(name: str) -> nodes.table:
    """The declared capabilities of backend ``name``: what (the field, as code, and its meaning) / declared."""
    rows = [
        ([nodes.literal(field, field), nodes.Text(f": {what}")], declared)
        for field, what, declared in tables.capability_rows(name)
    ]
    return table_node(["what", "declared"], rows, set(), [70, 30])


class CapabilitiesDirective(_Directive):
    """``.. ocp-capabilities:: NAME``."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        return [capabilities_table(self._name())]


class ProblemSupportDirective(_Directive):
    """``.. ocp-problem-support:: NAME``."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        return [table_node(["problem", "check_problem's answer"], tables.support_rows(self._name()), set(), [25, 75])]


def solver_defaults_table(name: str) -> nodes.table:
    """The inner solver's options backend ``name`` sets: the constant (as code) and when it applies / option / value."""
    rows: list[tuple[Any, ...]] = []
    last = None
    for constant, when, option, value in tables.solver_settings_rows(name):
        first = [nodes.literal(constant, constant), nodes.Text(f": {when}")] if constant != last else ""
        rows.append((first, option, value))
        last = constant
    return table_node(["set", "option", "value"], rows, {1, 2}, [50, 30, 20])


class SolverDefaultsDirective(_Directive):
    """``.. ocp-solver-defaults:: NAME``."""

    required_arguments = 1

    def run(self) -> list[nodes.Node]:
        name = self._name()
        if name not in tables.SOLVER_SETTINGS:
            raise self.error(
                f"{self.name}: {name} keeps no inner-solver settings table ({', '.join(tables.SOLVER_SETTINGS)})"
            )
        return [solver_defaults_table(name)]


def _check_tables(app: Sphinx) -> None:
    """Warn for each page of this site whose committed tables (:mod:`write_tables`) are not current."""
    import write_tables

    if not app.config.ocp_docs_check_tables or Path(app.srcdir).resolve() != write_tables.DOCS:
        return
    for line in write_tables.check():
        logger.warning("ocp_docs: %s", line)


def _reproduce(app: Sphinx) -> None:
    """Run the paper's reproduction into ``generated/reproduce`` and write ``generated/paper_claims.md``."""
    src = Path(app.srcdir)
    gen = src / "generated"
    out = gen / "reproduce"
    gen.mkdir(exist_ok=True)
    reuse = os.environ.get("OCP_DOCS_REUSE_REPRODUCTION") == "1" and (out / "summary.md").is_file()
    if app.config.ocp_docs_reproduce and not reuse:
        cmd = [sys.executable, "-m", "ocp_toolbox.lab.cli", "reproduce", "--out", str(out)]
        logger.info("ocp_docs: running %s", " ".join(cmd[2:]))
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        if not (out / "summary.md").is_file():
            raise ExtensionError(f"ocp_docs: the reproduction wrote no summary.md:\n{done.stdout}\n{done.stderr}")
        if done.returncode != 0:  # parts failed: the summary lists them, the page shows the notes
            logger.info("ocp_docs: the reproduction exited %d: %s", done.returncode, done.stderr.strip()[-500:])
        logger.info("ocp_docs: reproduction done in %.0f s", time.perf_counter() - t0)
    if (out / "summary.md").is_file():
        (gen / "paper_claims.md").write_text(tables.paper_markdown(out, "generated/reproduce"))
    else:
        (gen / "paper_claims.md").write_text(
            "The reproduction was not run in this build (`ocp_docs_reproduce = False`); run "
            "`ocp-toolbox reproduce --out reproduce-out` and read `reproduce-out/summary.md`.\n"
        )


def setup(app: Sphinx) -> dict[str, Any]:
    """Register the directives, the config value and the reproduction run."""
    app.add_config_value("ocp_docs_reproduce", True, "env", [bool])
    app.add_config_value("ocp_docs_check_tables", True, "env", [bool])
    app.add_directive("ocp-options", OptionsDirective)
    app.add_directive("ocp-statuses", StatusesDirective)
    app.add_directive("ocp-status-mapping", StatusMappingDirective)
    app.add_directive("ocp-capabilities", CapabilitiesDirective)
    app.add_directive("ocp-problem-support", ProblemSupportDirective)
    app.add_directive("ocp-solver-defaults", SolverDefaultsDirective)
    app.connect("builder-inited", _check_tables, priority=390)
    app.connect("builder-inited", _reproduce, priority=400)  # before sphinx-gallery runs the tutorials
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
