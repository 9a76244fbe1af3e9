"""Settings dataclasses as the single source of each default, and the command-line options made from them.

A settings class (:class:`psirl.irl.sirl.SIRLConfig`, :class:`psirl.irl.birl.BIRLConfig`,
:class:`psirl.irl.maxent.PointFitConfig`) declares each field with :func:`option`: its default and its help text
(plus, where the command line needs them, the flag, the allowed choices, the smallest integer, the type of a
``None`` default). :func:`add_arguments` turns the fields into ``argparse`` options with those defaults, so the
command line never repeats a default, a choice list or a help text; :func:`from_args` builds the settings from
the parsed options. This module imports nothing heavy (``psirl --help`` stays fast).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Iterable
from typing import Any

__all__ = ["option", "add_arguments", "from_args"]


def option(
    default: Any,
    help: str,
    *,
    flag: str | None = None,
    choices: Iterable[str] | None = None,
    minimum: int | None = None,
    type: Callable[[str], Any] | None = None,
    default_text: str | None = None,
    cli: bool = True,
) -> Any:
    """A dataclass field with ``default`` and its command-line description as metadata.

    Parameters
    ----------
    default
        The field's default (immutable).
    help : str
        What the setting means (the command line appends ``(default: ...)``).
    flag : str, optional
        The option's name, e.g. ``"--lr"`` (default: ``--`` and the field name with ``-`` for ``_``).
    choices : iterable of str, optional
        The allowed values (the library's own tuple, so the command line offers exactly those).
    minimum : int, optional
        Integer options: the smallest value accepted.
    type : callable, optional
        The option's parser when it cannot be read off the default (a ``None`` default).
    default_text : str, optional
        How the help text names the default (e.g. ``"unbounded"`` for ``None``).
    cli : bool
        Whether the command line offers the setting at all.
    """
    metadata = {"help": help, "flag": flag, "choices": None if choices is None else tuple(choices)}
    metadata.update(minimum=minimum, type=type, default_text=default_text, cli=cli)
    return dataclasses.field(default=default, metadata=metadata)


def _int_at_least(lowest: int | None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if lowest is not None and value < lowest:
            raise argparse.ArgumentTypeError(f"must be an integer >= {lowest}, got {value}")
        return value

    return parse


def add_arguments(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    defaults: Any = None,
    skip: Iterable[str] = (),
    flags: dict[str, str] | None = None,
) -> None:
    """Add one option per field of the settings dataclass ``cls`` (declared with :func:`option`) to ``parser``.

    ``defaults`` (an instance of ``cls``) overrides the class defaults (e.g. DSIRL's diagonal covariances);
    ``skip`` leaves fields out; ``flags`` renames options. Each option's destination is the field name.
    """
    defaults = cls() if defaults is None else defaults
    skip, flags = set(skip), flags or {}
    for field in dataclasses.fields(cls):
        meta = field.metadata
        if field.name in skip or not meta.get("cli", True) or "help" not in meta:
            continue
        default = getattr(defaults, field.name)
        flag = flags.get(field.name) or meta.get("flag") or "--" + field.name.replace("_", "-")
        shown = meta.get("default_text") or default
        kwargs: dict[str, Any] = {"dest": field.name, "default": default}
        if isinstance(field.default, bool):
            kwargs["action"] = argparse.BooleanOptionalAction
            kwargs["help"] = f"{meta['help']} (default: {'yes' if default else 'no'})"
        else:
            if meta.get("choices") is not None:
                kwargs["choices"] = meta["choices"]
            elif meta.get("type") is not None:
                kwargs["type"] = meta["type"]
            elif isinstance(field.default, int):
                kwargs["type"] = _int_at_least(meta.get("minimum"))
            elif isinstance(field.default, float):
                kwargs["type"] = float
            kwargs["help"] = f"{meta['help']} (default: {shown})"
        parser.add_argument(flag, **kwargs)


def from_args(cls: type, args: argparse.Namespace, **overrides: Any) -> Any:
    """An instance of the settings dataclass ``cls`` from the options :func:`add_arguments` added (fields not
    among the parsed options keep their defaults); ``overrides`` win over both."""
    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls) if hasattr(args, f.name)}
    return cls(**{**values, **overrides})
