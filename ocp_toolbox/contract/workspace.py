"""What a backend compiles from a problem, kept by the backend and released with the problem.

A backend's compiled objects (QP and NLP solver instances, horizon models, cvxpy problems,
derived problems) belong to the backend: a solver keeps its own as attributes, and where
several solvers of one problem should share a compilation (a horizon model that takes seconds
to generate), the backend keeps a :class:`ProblemCache` at module level. It is keyed weakly by
the problem, so it never keeps a problem alive and drops an entry when its problem goes away;
the problem object itself holds no backend state (:meth:`~ocp_toolbox.model.problem.OCP.cached`
is for the problem's own derived tables only).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

__all__ = ["ProblemCache"]

T = TypeVar("T")


class ProblemCache(Generic[T]):
    """Values a backend derives from a problem, per problem, released when the problem is.

    Parameters
    ----------
    owner : str
        Who keeps the cache (a backend's name), for :meth:`__repr__`.

    Examples
    --------
    >>> from ocp_toolbox.contract.workspace import ProblemCache
    >>> models: ProblemCache[object] = ProblemCache("my-backend")
    >>> class Problem:  # any object that takes weak references (an OCP does)
    ...     pass
    >>> p = Problem()
    >>> first = models.get(p, ("model", 20), object)
    >>> models.get(p, ("model", 20), object) is first
    True
    >>> len(models)
    1
    >>> del p
    >>> len(models)
    0
    """

    def __init__(self, owner: str) -> None:
        self.owner = owner
        self._by_problem: weakref.WeakKeyDictionary[Any, dict[Hashable, T]] = weakref.WeakKeyDictionary()

    def get(self, problem: Any, key: Hashable, build: Callable[[], T]) -> T:
        """The value of ``problem`` under ``key``: built by ``build()`` on first use, kept while the problem lives."""
        entries = self._by_problem.get(problem)
        if entries is None:
            entries = self._by_problem[problem] = {}
        try:
            return entries[key]
        except KeyError:
            value = entries[key] = build()
            return value

    def clear(self, problem: Any = None) -> None:
        """Drop what was kept for ``problem`` (every problem's, when ``None``)."""
        if problem is None:
            self._by_problem.clear()
        else:
            self._by_problem.pop(problem, None)

    def __len__(self) -> int:
        return len(self._by_problem)

    def __repr__(self) -> str:
        return f"<ProblemCache of {self.owner!r}: {len(self)} problems>"
