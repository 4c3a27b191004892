"""Comparative benchmark: problems x solvers x scenarios x seeds, from a TOML config.

Every cell builds its OCP by problem name, makes its own solver by name (so its numbers are a
new solver's wherever it runs), simulates the controller with the shared simulator and scores
it with the shared evaluator; the suite itself knows no backend and no problem by name:
configs list them as data. The default config (``ocp-toolbox bench`` without ``--config``) is
the one a problem package registers as ``default`` in the ``ocp_toolbox.configs`` entry points
(``ocp-toolbox bench --print-config`` shows it). Results are written whole or not at all: everything goes to a
hidden temporary folder beside ``out`` that replaces ``out`` in one rename at the end.

Config keys (all optional; without ``[problems]``, the default config's problems)::

    [run]        seeds, rollouts, n_phases, latency_phases, speed_baseline, divergence_bound
    [problems.NAME]   factory = a registered problem name | "module:function", options = {...}
    [solvers]    names = "all" | [..];  [solvers.options.NAME] = backend options
    [solvers.variants.LABEL]  solver = NAME, options = {...}  (a backend again, other options)
    [[scenarios]]     name, noise_scale, n_phases, rollouts, problem_options = {...},
                      start = "spread" | "nominal", problems = [..], solvers = [..]
    [[sweeps]]        name, plus scenario keys (fixed values), and axes (lists of values):
                      parameter = AXIS, values = [..]       one axis
                      grid = { AXIS = [..], ... }           the Cartesian product of the axes
                      zip = { AXIS = [..], ... }            lists of one length, taken together (a table, or
                                                            several [[sweeps.zip]] tables), crossed with the grid
                      AXIS: noise_scale, rollouts, n_phases, start, seed, problem.KEYWORD (of the problem
                      factory), solver.OPTION (of every solver of the sweep)

Every cell records every value that defines it (its problem and solver options whole, its
scenario settings, its seed, and ``axes``: the values the sweep gave it), and the results
come out as one tidy table too, one row per cell with every axis value and every metric
(``cells.csv``, and ``cells.parquet`` where pandas and pyarrow are installed). Each row also
says which of its starts any controller can recover at all (``recoverable``, per start, from the
clairvoyant check of :mod:`ocp_toolbox.harness.viability`, computed once per distinct problem,
starts, noise and loop) and the success rate over those (``success_rate_recoverable``). Cells run
serially in this process, or on Dask (``workers=`` a local cluster, ``scheduler=`` a running
one; see :mod:`ocp_toolbox.lab.distributed`) with the same metrics, timings aside; ``ocp-toolbox
bench`` by default runs them on a local cluster of a worker process per core. Wherever the
rollouts ran, the call times are measured afterwards, serially in this process (see :mod:`.latency`).

The modules: :mod:`.source` (the config's TOML text, errors pointing at its lines),
:mod:`.axes` (sweep axes), :mod:`.config` (the config parsed into cells), :mod:`.runner`
(running the cells, :func:`.run_bench`), :mod:`.latency` (the call times), :mod:`.report`
(``report.md`` and figures) and :mod:`.tables` (``metrics.csv``, the tidy table as CSV and Parquet).
"""

from __future__ import annotations

from .axes import SWEEP_AXES
from .config import BenchConfig, Cell, cell_ids, load_config
from .report import cost_ratios
from .runner import failed_cells, recoverable_starts, run_bench, run_cell, run_rollouts
from .source import DEFAULT, available_configs, config_text
from .tables import tidy_table, write_table

__all__ = [
    "DEFAULT",
    "BenchConfig",
    "Cell",
    "SWEEP_AXES",
    "available_configs",
    "cell_ids",
    "config_text",
    "cost_ratios",
    "failed_cells",
    "load_config",
    "recoverable_starts",
    "run_bench",
    "run_cell",
    "run_rollouts",
    "tidy_table",
    "write_table",
]
