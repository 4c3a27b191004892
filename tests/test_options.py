"""The shared typed options base: names, types, unused base fields, documentation rows."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import pytest

import ocp_toolbox as ot
from ocp_toolbox.contract.options import SolverOptions, doc


@dataclass(frozen=True)
class DemoOptions(SolverOptions):
    mode: Literal["fast", "exact"] = doc("fast", "How to solve.")
    tolerance: float = doc(1e-6, "Stopping tolerance.")
    unsupported = {"solver_options": "there is no inner solver"}

    def validate(self, who: str) -> None:
        if not self.tolerance > 0:
            raise ot.SolverOptionError(f"{who}: tolerance must be positive; got {self.tolerance!r}.")


def test_defaults_and_coercion():
    opts = DemoOptions.from_kwargs("demo", {"tolerance": 1, "horizon": np.int64(12)})
    assert opts.tolerance == 1.0 and isinstance(opts.tolerance, float)
    assert opts.horizon == 12 and type(opts.horizon) is int
    assert opts.mode == "fast" and opts.warm_start is True
    assert opts.replace(mode="exact").mode == "exact" and opts.mode == "fast"


@pytest.mark.parametrize(
    ("given", "pattern"),
    [
        ({"tolerence": 1e-3}, r"no option 'tolerence'.*Did you mean 'tolerance'"),
        ({"mode": "slow"}, r"'mode' must be 'fast' \| 'exact'"),
        ({"tolerance": "small"}, r"'tolerance' must be float"),
        ({"warm_start": 1}, r"'warm_start' must be bool"),
        ({"horizon": 0}, "positive number of samples"),
        ({"solver_options": {"a": 1}}, "does not use option 'solver_options': there is no inner solver"),
        ({"tolerance": -1.0}, "tolerance must be positive"),
    ],
)
def test_bad_options_are_typed_errors_that_say_why(given, pattern):
    with pytest.raises(ot.SolverOptionError, match=pattern):
        DemoOptions.from_kwargs("demo", given)


def test_describe_lists_every_field_with_type_default_and_doc():
    rows = {r.name: r for r in DemoOptions.describe()}
    assert list(rows) == ["horizon", "warm_start", "solver_options", "mode", "tolerance"]
    assert rows["tolerance"].type == "float" and rows["tolerance"].default == 1e-6
    assert rows["solver_options"].doc.startswith("Not used")
    assert all(r.doc for r in rows.values())
