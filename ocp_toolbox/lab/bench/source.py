"""The TOML text of a benchmark config, and config errors that point at the offending line.

A config comes from a registered name (entry points ``ocp_toolbox.configs``), a path or TOML
text (:func:`config_text`); the checks of :mod:`.config` and :mod:`.axes` raise their
:class:`~ocp_toolbox.errors.ConfigError` through :func:`config_error` and :func:`axis_error`,
which find the line where the key is written.
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Any

from ...contract import plugins
from ...errors import ConfigError

DEFAULT = "default"  # the registered config that runs without --config


def available_configs() -> list[str]:
    """Names of the registered benchmark configs (entry points ``ocp_toolbox.configs``), sorted."""
    return plugins.names(plugins.CONFIGS)


def config_text(source: str | Path | None = None) -> str:
    """The TOML text of a config: ``None`` for the registered default, a registered name, a path, or TOML text.

    Raises
    ------
    ConfigError
        If the file does not exist, or no config is registered under the name.
    """
    if source is None:
        if DEFAULT not in available_configs():
            raise ConfigError(
                f"no default benchmark config is registered (entry point {DEFAULT!r} of {plugins.CONFIGS!r}); "
                "pass one with --config PATH, or install the package that provides it."
            )
        source = DEFAULT
    if isinstance(source, str) and (source in available_configs() or plugins.is_reference(source)):
        return plugins.read_text(plugins.find(plugins.CONFIGS, source, "config", ConfigError))
    if isinstance(source, Path) or (isinstance(source, str) and "\n" not in source and source.endswith(".toml")):
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"config file {str(path)!r} does not exist.")
        return path.read_text()
    return str(source)


def line_of(text: str, key: str) -> int | None:
    """The number of the first line of ``text`` that writes the last part of the dotted ``key`` (``None``: none)."""
    needle = key.split(".")[-1]
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith(needle) or stripped.startswith(f'"{needle}"') or f"[{needle}" in stripped:
            return number
    return None


def config_error(text: str, key: str, message: str) -> ConfigError:
    """A config error about ``key``, with the line of ``text`` where it is written (see :func:`line_of`)."""
    line = line_of(text, key)
    where = f" (line {line})" if line else ""
    return ConfigError(f"config key {key!r}{where}: {message}")


def check_keys(text: str, table: dict[str, Any], allowed: set[str], where: str) -> None:
    """Refuse a key of ``table`` (the table ``where`` of the config) that is not ``allowed``, suggesting the closest.

    Raises
    ------
    ConfigError
        For the first unknown key, naming it, its line, the closest allowed key and all of them.
    """
    for key in table:
        if key not in allowed:
            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else ""
            raise config_error(text, f"{where}.{key}", f"unknown key.{hint} Allowed: {', '.join(sorted(allowed))}.")


def positive_int(text: str, value: Any, key: str) -> int:
    """``value``, the value of ``key``, if it is a positive integer (not a bool).

    Raises
    ------
    ConfigError
        Otherwise, naming the key and its line.
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise config_error(text, key, f"must be a positive integer; got {value!r}.")
    return value


def line_with(text: str, needle: str) -> int | None:
    """The number of the first line of ``text`` that contains ``needle`` (``None``: none)."""
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            return number
    return None


def axis_error(text: str, key: str, axis: str, message: str) -> ConfigError:
    """A config error about an axis, with the line where it is written (quoted, dotted or plain)."""
    line = next(
        (n for n in (line_with(text, f'"{axis}"'), line_with(text, f"{axis} ="), line_with(text, f"'{axis}'")) if n),
        line_of(text, key),
    )
    where = f" (line {line})" if line else ""
    return ConfigError(f"config key {key!r}{where}: {message}")
