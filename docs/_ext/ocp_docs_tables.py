"""The generated parts of the documentation, as plain data (no Sphinx needed: ``tests/test_docs.py`` reads them).

- :func:`option_rows`: every option of a backend (name, type, default, meaning), from its
  options class (:meth:`ocp_toolbox.SolverOptions.describe`);
- :func:`status_rows` / :func:`status_mapping_rows`: the shared status table
  (:class:`ocp_toolbox.Status`) and a backend's mapping of its inner solver's outcomes onto
  it, where the backend keeps one as a table (:data:`STATUS_MAPPINGS`);
- :func:`solver_settings_rows`: the inner solver's options a backend sets itself (which
  ``solver_options`` override), where it keeps them as module constants (:data:`SOLVER_SETTINGS`);
- :func:`capability_rows`: what a backend declares it takes and does
  (:class:`ocp_toolbox.contract.capabilities.Capabilities`), one row per field;
- :func:`support_rows`: whether a backend takes each registered problem (and a
  time-invariant one), with the refusal message the backend gives;
- :func:`paper_claims` / :func:`paper_markdown`: the claim table of an ``ocp-toolbox
  reproduce`` run (``summary.md``), for the paper page.

:mod:`ocp_docs` (the Sphinx extension) turns these rows into tables; :mod:`write_tables` writes
them into the pages as plain reStructuredText (or Markdown), so that they read on GitHub too.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "backend_names",
    "options_class",
    "option_rows",
    "status_rows",
    "status_mapping_rows",
    "STATUS_MAPPINGS",
    "SOLVER_SETTINGS",
    "solver_settings_rows",
    "capability_rows",
    "format_capability",
    "support_rows",
    "paper_claims",
    "paper_markdown",
    "format_default",
]

#: Backend -> (module, attribute, what its keys are): the backends whose status mapping is a table.
STATUS_MAPPINGS: dict[str, tuple[str, str, str]] = {
    "ipopt-ms": ("solvers.ipopt_ms.status", "IPOPT_STATUS", "IPOPT return status (as CasADi reports it)"),
    "fatrop-ms": ("solvers.fatrop_ms.status", "FATROP_STATUS", "fatrop return status (as CasADi reports it)"),
    "cvxpy-mpc": ("solvers.cvxpy_mpc.status", "CVX_STATUS", "cvxpy problem status"),
}

#: Backend -> (module, its dictionaries of the inner solver's options that the backend sets, in the order applied).
SOLVER_SETTINGS: dict[str, tuple[str, tuple[str, ...]]] = {
    "ipopt-ms": ("solvers.ipopt_ms.options", ("IPOPT_DEFAULTS", "IPOPT_WARM", "IPOPT_LQ")),
    "fatrop-ms": ("solvers.fatrop_ms.options", ("FATROP_DEFAULTS", "FATROP_WARM")),
}


def backend_names() -> list[str]:
    """Every backend registered (entry points ``ocp_toolbox.solvers``), installed here or not."""
    from ocp_toolbox.contract import plugins

    return sorted(plugins.registered(plugins.SOLVERS))


def solver_class(name: str) -> type:
    """The solver class of backend ``name``, loaded from its entry point.

    Unlike :func:`ocp_toolbox.solver_class` this does not require the backend's optional
    dependencies (``cvxpy`` for ``cvxpy-mpc``): backends import them lazily, so their options
    and problem checks can be documented where they are not installed.
    """
    from ocp_toolbox.contract import plugins

    return plugins.load_reference(plugins.registered(plugins.SOLVERS)[name])


def options_class(name: str) -> type:
    """The options dataclass of backend ``name`` (``Solver.Options``)."""
    return solver_class(name).Options


def format_default(value: Any) -> str:
    """A default as the user would type it."""
    if isinstance(value, float) and value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e5):
        return f"{value:g}"
    return repr(value)


def option_rows(name: str) -> list[tuple[str, str, str, str]]:
    """``(option, type, default, meaning)`` of every option backend ``name`` accepts, base options first."""
    cls = options_class(name)
    rows = [(r.name, r.type, format_default(r.default), r.doc) for r in cls.describe()]
    names = list(cls.names())
    if [r[0] for r in rows] != names:  # describe() is the documented view of the keywords; never fewer
        raise RuntimeError(f"{name}: Options.describe() lists {[r[0] for r in rows]}, the keywords are {names}")
    return rows


def status_rows() -> list[tuple[str, str, int, str]]:
    """``(member, value, code, usable)`` of every :class:`ocp_toolbox.Status`."""
    import ocp_toolbox as ot

    return [(s.name, s.value, s.code, "yes" if s.success else "no") for s in ot.Status]


def status_mapping_rows(name: str) -> tuple[str, list[tuple[str, str]]]:
    """What backend ``name``'s inner solver reports, and ``(its status, the toolbox's Status)`` for each."""
    module, attr, what = STATUS_MAPPINGS[name]
    table = getattr(importlib.import_module(module), attr)
    return what, [(str(key), f"{value.name} ({value.value})") for key, value in table.items()]


def _doc_comment(module: Any, attr: str) -> str:
    """The ``#:`` comment above ``attr``'s assignment in ``module``'s source, as plain text ("" where none)."""
    lines = inspect.getsource(module).splitlines()
    for i, line in enumerate(lines):
        if re.match(rf"{re.escape(attr)}\s*[:=]", line):
            words: list[str] = []
            j = i - 1
            while j >= 0 and lines[j].startswith("#:"):
                words.insert(0, lines[j][2:].strip())
                j -= 1
            return _plain(" ".join(words))
    raise RuntimeError(f"{module.__name__}.{attr}: no assignment found in its source")


def solver_settings_rows(name: str) -> list[tuple[str, str, str, str]]:
    """``(constant, when it applies, option, value)`` of each inner-solver option backend ``name`` sets.

    Parameters
    ----------
    name : str
        A backend of :data:`SOLVER_SETTINGS`.

    Returns
    -------
    list of tuple of str
        One row per option, the constants in the order the backend applies them and each
        constant's options in its own order; ``when`` is the constant's ``#:`` comment and
        ``value`` is written as :func:`format_default` writes a default.
    """
    module_name, attrs = SOLVER_SETTINGS[name]
    module = importlib.import_module(module_name)
    rows = []
    for attr in attrs:
        when = _doc_comment(module, attr)
        for option, value in getattr(module, attr).items():
            rows.append((attr, when, str(option), format_default(value)))
    return rows


def _plain(text: str) -> str:
    """reStructuredText inline markup as plain text: ``:role:`~a.b.C``` -> ``C``, double backquotes dropped."""
    text = re.sub(r":\w+:`~[\w.]*?(\w+)`", r"\1", text)
    text = re.sub(r":\w+:`([^`]+)`", r"\1", text)
    return text.replace("``", "")


def _attribute_docs(cls: type) -> dict[str, str]:
    """Attribute -> its description, from the ``Attributes`` section of ``cls``'s numpydoc docstring, as plain text."""
    lines = inspect.cleandoc(cls.__doc__ or "").splitlines()
    docs: dict[str, list[str]] = {}
    current: list[str] | None = None
    inside = False
    for i, line in enumerate(lines):
        underline = i + 1 < len(lines) and set(lines[i + 1].strip()) == {"-"}
        if underline:  # a section heading
            inside = line.strip() == "Attributes"
            current = None
        elif inside and line and not line[0].isspace() and " : " in line:  # "name : type"
            current = docs.setdefault(line.split(" : ", 1)[0].strip(), [])
        elif inside and current is not None and line.strip() and not set(line.strip()) == {"-"}:
            current.append(line.strip())
    return {name: _plain(" ".join(words)) for name, words in docs.items()}


def format_capability(value: Any) -> str:
    """A declared capability as the table shows it: yes/no, the word declared, the structures' phrases."""
    from ocp_toolbox.model.structure import FEATURE_TEXT

    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, str):
        return value
    if isinstance(value, Mapping):
        return "; ".join(f"{FEATURE_TEXT[key]}: {text}" for key, text in value.items()) or "none"
    return "; ".join(FEATURE_TEXT[key] for key in value) or "none"


def capability_rows(name: str) -> list[tuple[str, str, str]]:
    """``(field, what, declared)`` for every field of backend ``name``'s declared ``capabilities``, in field order.

    ``what`` is the field's description in :class:`~ocp_toolbox.contract.capabilities.Capabilities`;
    ``declared`` the backend's value (:func:`format_capability`). The class is loaded without the
    backend's optional dependencies (:func:`solver_class`): ``capabilities`` is a class attribute.
    """
    from ocp_toolbox.contract.capabilities import Capabilities

    declared = solver_class(name).capabilities
    docs = _attribute_docs(Capabilities)
    rows = []
    for f in dataclasses.fields(Capabilities):
        if f.name not in docs:  # every field is documented: the table never drops one
            raise RuntimeError(f"Capabilities.{f.name} has no entry in the Attributes section of its docstring")
        rows.append((f.name, docs[f.name], format_capability(getattr(declared, f.name))))
    return rows


def _time_invariant_probe() -> Any:
    """A time-invariant double integrator with a control box (the README's example without its parameter)."""
    import casadi as ca

    import ocp_toolbox as ot

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return ot.OCP(
        states=x,
        controls=u,
        dynamics=ca.vertcat(x[1], u),
        dt=0.1,
        phase_duration=None,
        horizon=2.0,
        running_cost=x[0] ** 2 + x[1] ** 2 + u**2,
        terminal_cost=10 * (x[0] ** 2 + x[1] ** 2),
        control_bounds=([-1], [1]),
        name="double integrator (time-invariant)",
    )


_PROBES: dict[str, Any] = {}


def _probes() -> dict[str, Any]:
    if not _PROBES:
        import ocp_toolbox as ot

        for problem in ot.available_problems():
            _PROBES[problem] = ot.make_problem(problem)
        _PROBES["a time-invariant double integrator"] = _time_invariant_probe()
    return _PROBES


def support_rows(name: str) -> list[tuple[str, str]]:
    """``(problem, answer)``: ``"accepted"``, or the message backend ``name`` refuses the problem with."""
    import ocp_toolbox as ot

    cls = solver_class(name)
    rows = []
    for label, ocp in _probes().items():
        try:
            cls.check_problem(ocp)
            answer = "accepted"
        except ot.OCPToolboxError as exc:
            answer = f"refused ({type(exc).__name__}): {exc}"
        rows.append((label, answer))
    return rows


def _split_row(line: str) -> tuple[str, str, str, str]:
    """One row ``| claim | paper | measured | [fig](fig) |`` of summary.md; only "measured" may hold pipes."""
    parts = line.strip().strip("|").split(" | ")
    parts = [p.strip() for p in parts]
    claim, paper, figure = parts[0], parts[1], parts[-1]
    measured = " | ".join(parts[2:-1])
    match = re.fullmatch(r"\[([^\]]+)\]\(([^)]+)\)", figure)
    return claim, paper, measured, match.group(2) if match else figure


def paper_claims(folder: str | Path) -> dict[str, Any]:
    """The claim rows, header and notes of ``summary.md`` in ``folder`` (an ``ocp-toolbox reproduce`` output)."""
    text = (Path(folder) / "summary.md").read_text()
    lines = text.splitlines()
    header, claims, notes = [], [], []
    state = "header"
    for line in lines:
        if line.startswith("| paper's claim"):
            state = "table"
            continue
        if state == "table" and line.startswith("| ---"):
            continue
        if state == "table" and line.startswith("| "):
            claims.append(_split_row(line))
            continue
        if state == "table":
            state = "after"
        if state == "header" and not line.startswith("# "):
            header.append(line)
        elif state == "after" and line.startswith("- "):
            notes.append(line[2:])
    numbers_file = Path(folder) / "numbers.json"
    numbers = json.loads(numbers_file.read_text()) if numbers_file.is_file() else {}
    return {"header": "\n".join(header).strip(), "claims": claims, "notes": notes, "numbers": numbers}


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def paper_markdown(folder: str | Path, image_prefix: str) -> str:
    """The paper page's generated part (Markdown): the run's header, the claim table, its notes and figures.

    Parameters
    ----------
    folder : path
        The output folder of the reproduction run.
    image_prefix : str
        Path of ``folder`` as the including page should reference its figures.
    """
    data = paper_claims(folder)
    out = [
        data["header"],
        "",
        "| paper's claim | paper's figure | measured here | figure |",
        "| --- | --- | --- | --- |",
    ]
    for claim, paper, measured, figure in data["claims"]:
        out.append(f"| {_cell(claim)} | {_cell(paper)} | {_cell(measured)} | [{figure}](#{_anchor(figure)}) |")
    if data["notes"]:
        out += ["", "Notes of the run:", ""] + [f"- {n}" for n in data["notes"]]
    out.append("")
    seen = []
    for *_, figure in data["claims"]:
        if figure not in seen:
            seen.append(figure)
    seen += sorted(p.name for p in Path(folder).glob("*.png") if p.name not in seen)  # the figures no claim cites
    for figure in seen:
        if not (Path(folder) / figure).is_file():
            continue
        out += [
            f"({_anchor(figure)})=",
            f"```{{figure}} {image_prefix}/{figure}",
            ":width: 90%",
            "",
            f"`{figure}`",
            "```",
            "",
        ]
    return "\n".join(out)


def _anchor(figure: str) -> str:
    return "fig-" + re.sub(r"[^a-z0-9]+", "-", figure.lower().removesuffix(".png")).strip("-")
