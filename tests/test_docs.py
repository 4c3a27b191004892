"""The documentation's generated parts: each backend page lists exactly the options that backend accepts.

The option tables come from ``docs/_ext/ocp_docs_tables.py`` (plain data, no Sphinx needed);
the Sphinx directive that renders them (``docs/_ext/ocp_docs.py``) is checked by a small
build of a temporary project, skipped where Sphinx is not installed. The full site is built
by ``.ci/run`` (``python -m sphinx -W -b html docs docs/_build/html``).
"""

from __future__ import annotations

import dataclasses
import re
import sys
from pathlib import Path

import pytest
from conftest import sphinx_project

import ocp_toolbox as ot

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_ext"))

import ocp_docs_tables as tables  # noqa: E402
import test_readme  # noqa: E402 - runs a page's Python blocks (tests/ is on sys.path under pytest)

BACKENDS = tables.backend_names()  # every registered backend, installed here or not


def page(name: str) -> Path:
    return DOCS / "backends" / f"{name}.rst"


# The Python blocks of the backend pages that test_readme.py does not run already.
PAGE_BLOCKS = [
    (name, start, code)
    for name in BACKENDS
    if page(name) not in test_readme.EXAMPLE_FILES
    for start, code in test_readme.rst_blocks(page(name))
]


@pytest.mark.parametrize(("name", "start", "code"), PAGE_BLOCKS, ids=[f"{n}-line{s + 1}" for n, s, _ in PAGE_BLOCKS])
def test_backend_page_examples_run(name: str, start: int, code: str, tmp_path: Path) -> None:
    """Each Python block of a backend page runs as written and prints what its comments say (as README's blocks)."""
    if name not in ot.available_solvers():
        pytest.skip(f"{name} is not installed here")
    test_readme.test_readme_block_runs(page(name).name, start, code, tmp_path)


@pytest.mark.parametrize("name", BACKENDS)
def test_each_backend_has_a_page_with_its_generated_option_table(name: str) -> None:
    text = page(name).read_text()  # the tables as committed text (docs/_ext/write_tables.py; tests/test_docs_tables.py)
    assert re.findall(r"^\.\. BEGIN GENERATED: ocp-options (\S+)$", text, flags=re.M) == [name]
    assert f".. BEGIN GENERATED: ocp-problem-support {name}\n" in text
    assert f".. BEGIN GENERATED: ocp-capabilities {name}\n" in text
    assert f"   {name}\n" in (DOCS / "backends" / "index.rst").read_text()  # in the toctree


@pytest.mark.parametrize("name", BACKENDS)
def test_option_table_lists_exactly_the_options_the_backend_accepts(name: str) -> None:
    cls = tables.options_class(name)
    assert name not in ot.available_solvers() or cls is ot.solver_class(name).Options
    rows = tables.option_rows(name)
    assert [r[0] for r in rows] == list(cls.names())
    assert all(r[1] and r[3] for r in rows)  # a type and a meaning for every option
    defaults = cls.from_kwargs(name, {}).as_dict()
    for option, _, default, _ in rows:  # each default as the table shows it is the option's default
        assert default == tables.format_default(defaults[option])
    # What the table lists is what the backend accepts: every listed option passes the options check,
    # and a name that is not listed is refused (checks that need the backend's optional dependencies).
    if name not in ot.available_solvers():
        pytest.skip(f"{name} is not installed here; its table was checked against its options class only")
    for option, *_ in rows:
        if option not in cls.unsupported:
            cls.from_kwargs(name, {option: defaults[option]})
    with pytest.raises(ot.SolverOptionError, match="has no option"):
        cls.from_kwargs(name, {"not_an_option": 1})


def test_status_tables_come_from_the_code() -> None:
    assert [r[0] for r in tables.status_rows()] == [s.name for s in ot.Status]
    from solvers.ipopt_ms.status import IPOPT_STATUS

    _, rows = tables.status_mapping_rows("ipopt-ms")
    assert [r[0] for r in rows] == list(IPOPT_STATUS)
    assert set(tables.STATUS_MAPPINGS) <= set(BACKENDS)
    assert set(BACKENDS) >= {"lqr", "ipopt-ms", "osqp-mpc", "cvxpy-mpc", "fbsde"}


@pytest.mark.parametrize("name", BACKENDS)
def test_capability_table_shows_every_declared_field(name: str) -> None:
    from ocp_toolbox.contract.capabilities import Capabilities
    from ocp_toolbox.contract.registry import solver_class

    cls = tables.solver_class(name)  # loads without the backend's optional dependencies
    assert name not in ot.available_solvers() or cls is solver_class(name)
    rows = tables.capability_rows(name)
    assert [r[0] for r in rows] == [f.name for f in dataclasses.fields(Capabilities)]
    for field, what, declared in rows:
        assert what and declared == tables.format_capability(getattr(cls.capabilities, field))
    shown = {field: declared for field, _, declared in rows}
    if not cls.capabilities.time_invariant:  # what the table says is what check_problem does
        assert dict(tables.support_rows(name))["a time-invariant double integrator"].startswith("refused")
        assert shown["time_invariant"] == "no"


def test_capability_rows_read_the_declarations() -> None:
    from ocp_toolbox.contract.registry import solver_class
    from ocp_toolbox.model.structure import FEATURE_TEXT

    fbsde = {field: declared for field, _, declared in tables.capability_rows("fbsde")}
    declared = solver_class("fbsde").capabilities
    assert declared.time_invariant is True and fbsde["time_invariant"] == "yes"
    assert declared.needs and fbsde["needs"] == "; ".join(FEATURE_TEXT[n] for n in declared.needs)
    ipopt = {field: declared for field, _, declared in tables.capability_rows("ipopt-ms")}
    assert solver_class("ipopt-ms").capabilities.nonlinear_dynamics is True and ipopt["nonlinear_dynamics"] == "yes"
    assert ipopt["needs"] == "none" and not solver_class("ipopt-ms").capabilities.needs


def test_support_rows_give_the_backends_own_refusal() -> None:
    rows = dict(tables.support_rows("osqp-mpc"))
    assert rows["lipm"] == "accepted"
    assert rows["pendulum"] == "accepted"  # through SQP
    assert dict(tables.support_rows("lqr"))["lipm"] == "accepted"
    probe = dict(tables.support_rows("fbsde"))["a time-invariant double integrator"]
    assert probe.startswith("refused") and "diffusion" in probe  # for its missing noise, not its time invariance


def test_osqp_mpc_prints_nothing_to_a_stdout_without_a_file() -> None:
    """The tutorials' output: sphinx-gallery's stdout has no file descriptor, and OSQP 1.x prints through it."""
    import contextlib
    import io

    from problems import lipm

    ocp = lipm.walking_ocp()
    ctrl = ot.make_solver("osqp-mpc", ocp, horizon=60).controller()
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        for k in range(5):
            ctrl(ocp.initial_state, k)
    assert printed.getvalue() == ""


def test_paper_claims_parse_a_summary_with_pipes_in_a_cell(tmp_path: Path) -> None:
    (tmp_path / "summary.md").write_text(
        "# Reproduction\n\nMeasured in 3 s.\n\n"
        "| paper's claim | paper's figure | measured here | figure |\n| --- | --- | --- | --- |\n"
        "| Fig. 4: walking | 20 shown | success 100%; |drift| = 0.001 m/s | [fig4.png](fig4.png) |\n"
        "\nNotes:\n\n- a note\n\nAll numbers are also in `numbers.json`.\n"
    )
    data = tables.paper_claims(tmp_path)
    assert data["claims"] == [("Fig. 4: walking", "20 shown", "success 100%; |drift| = 0.001 m/s", "fig4.png")]
    assert data["notes"] == ["a note"] and data["header"] == "Measured in 3 s."
    text = tables.paper_markdown(tmp_path, "generated/reproduce")
    assert "\\|drift\\|" in text


def test_generated_pages_build_without_warnings(tmp_path: Path) -> None:
    """A small project with the backend directives, built with warnings as errors; the HTML lists every option.

    It also lists every field of each backend's declared capabilities.
    """
    pytest.importorskip("sphinx", reason="sphinx is not installed (pip install -e '.[docs]')")
    from sphinx.cmd.build import build_main

    src = sphinx_project(tmp_path)
    lines = ["Backends", "========", "", ".. ocp-statuses::", "", ".. ocp-status-mapping:: ipopt-ms", ""]
    for name in BACKENDS:
        lines += [name, "-" * len(name), "", f".. ocp-options:: {name}", "", f".. ocp-problem-support:: {name}", ""]
        lines += [f".. ocp-capabilities:: {name}", ""]
    (src / "index.rst").write_text("\n".join(lines))
    out = tmp_path / "html"
    assert build_main(["-W", "-q", "-b", "html", str(src), str(out)]) == 0
    html = (out / "index.html").read_text()
    for name in BACKENDS:
        section = html.split(f'id="{name}"', 1)[1].split('<section id="', 1)[0]
        first = (
            r"<tr class=\"row-\w+\"><td><p><code class=\"docutils literal[^\"]*\"><span class=\"pre\">([^<]+)</span>"
        )
        listed = re.findall(first, section)  # the first cell of each row: the options, then the capabilities
        options = list(tables.options_class(name).names())
        assert listed == options + [r[0] for r in tables.capability_rows(name)], name
