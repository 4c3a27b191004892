"""Progress bars that show on a terminal only, unless asked for.

Every progress bar of the toolbox (FBSDE training, :func:`~ocp_toolbox.simulate`, the
benchmark's cells) goes through :func:`progress_bar`, so the rule is decided in one place:

- ``progress=None`` or ``"auto"``: a bar only when the stream it writes to (stderr by default)
  is a terminal. Redirected to a file or a pipe (a log, CI, ``nohup``), nothing is written:
  tqdm would otherwise append one line per refresh to the log.
- ``progress=True``: always a bar (e.g. a notebook, whose stderr is no terminal).
- ``progress=False``: never a bar.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import IO, Any, Literal

from .errors import InvalidInputError

__all__ = ["ProgressOption", "NoProgressBar", "progress_bar", "show_progress"]

#: What a ``progress=`` argument takes: ``True`` (force), ``False`` (never), ``None``/``"auto"`` (if a terminal).
ProgressOption = bool | Literal["auto"] | None


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # None (pythonw), closed, or not a file at all
        return False


def show_progress(progress: ProgressOption = None, file: IO[str] | None = None) -> bool:
    """Whether a progress bar is shown for the setting ``progress``.

    Parameters
    ----------
    progress : bool, "auto" or None
        ``True`` forces a bar, ``False`` turns it off, ``None`` or ``"auto"`` shows one only if
        ``file`` is a terminal.
    file : file-like, optional
        The stream the bar writes to (default ``sys.stderr``, as tqdm).

    Returns
    -------
    bool

    Raises
    ------
    InvalidInputError
        For any other value of ``progress``.
    """
    if progress is None or (isinstance(progress, str) and progress == "auto"):
        return _is_terminal(sys.stderr if file is None else file)
    if isinstance(progress, bool) or (isinstance(progress, int) and progress in (0, 1)):
        return bool(progress)
    raise InvalidInputError(
        f"progress must be True (always a bar), False (never) or None/'auto' (only on a terminal); got {progress!r}."
    )


class NoProgressBar:
    """Stand-in for a tqdm bar that shows nothing: iterates ``iterable`` as is, every method a no-op.

    ``disable`` is ``True`` as on a disabled tqdm bar, so callers can skip building postfix texts.
    """

    disable = True

    def __init__(self, iterable: Iterable[Any] | None = None) -> None:
        self.iterable = iterable

    def __iter__(self) -> Iterator[Any]:
        if self.iterable is None:
            raise TypeError("this progress bar was made without an iterable")
        # The plain iterator: no per-item overhead in timed loops.
        return iter(self.iterable)

    def __enter__(self) -> NoProgressBar:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def update(self, n: float = 1) -> None:
        """Do nothing (tqdm: advance by ``n``)."""

    def set_postfix(self, *args: Any, **kwargs: Any) -> None:
        """Do nothing (tqdm: set the text after the bar)."""

    def set_postfix_str(self, *args: Any, **kwargs: Any) -> None:
        """Do nothing (tqdm: set the text after the bar)."""

    def set_description(self, *args: Any, **kwargs: Any) -> None:
        """Do nothing (tqdm: set the text before the bar)."""

    def refresh(self, *args: Any, **kwargs: Any) -> None:
        """Do nothing (tqdm: redraw)."""

    def close(self) -> None:
        """Do nothing (tqdm: close the bar)."""


def progress_bar(
    iterable: Iterable[Any] | None = None,
    *,
    progress: ProgressOption = None,
    file: IO[str] | None = None,
    **kwargs: Any,
) -> Any:
    """A tqdm bar if :func:`show_progress` says so, else a :class:`NoProgressBar`.

    Parameters
    ----------
    iterable : iterable, optional
        What to iterate over (as tqdm's first argument); without it, drive the bar with ``update``.
    progress : bool, "auto" or None
        ``True`` forces a bar, ``False`` none, ``None``/``"auto"`` (default) a bar only if ``file``
        is a terminal.
    file : file-like, optional
        Where the bar writes (default ``sys.stderr``).
    **kwargs
        Passed to ``tqdm.auto.tqdm`` (``total``, ``desc``, ``unit``, ``leave``, ...).

    Returns
    -------
    tqdm.auto.tqdm or NoProgressBar
        Either way it supports iteration, ``update``, ``set_postfix``, ``set_postfix_str``,
        ``set_description``, ``close``, use as a context manager and the ``disable`` attribute.
    """
    if not show_progress(progress, file):
        return NoProgressBar(iterable)
    from tqdm.auto import tqdm  # imported only when a bar is shown

    if file is not None:
        kwargs["file"] = file
    return tqdm(iterable, **kwargs)
