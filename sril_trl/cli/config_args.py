"""Command-line flags derived from config dataclasses, so that every ``sril`` command spells a setting the same way.

:func:`add_config_arguments` adds one ``--kebab-case`` flag per dataclass field: its type from the annotation
(``int``, ``float``, ``str``, ``bool``, ``X | None``, ``tuple[str, ...]``: one or more values, space- or
comma-separated; ``tuple[int, int]``: ``HxW`` or the older ``H W``), its choices, metavar and help from the
field's ``metadata`` (``choices``, ``metavar``, ``help``, ``default_text``), its default in the help (each
class's, when several classes give the field different ones). A flag's value is ``None`` unless given (or
the caller's ``defaults``), so :func:`config_kwargs` collects just the given settings, ready for the config's
constructor (or ``make_policy``). A small helper instead of a library (``simple-parsing``, ``tyro``): the
flags must keep the names, forms and ``None``-when-not-given behaviour of the commands' existing ones, the
configs are flat and few, and each command picks a subset of fields -- a few dozen lines, no dependency.

Examples:
    >>> import argparse
    >>> from sril_trl.modules.config import ACTConfig, DiffusionConfig, PolicyConfig
    >>> parser = argparse.ArgumentParser()
    >>> add_config_arguments(parser, (PolicyConfig, ACTConfig, DiffusionConfig),
    ...                      only=("nheads", "dec_layers", "image_size", "cameras", "kl_weight"))
    ['nheads', 'dec_layers', 'image_size', 'cameras', 'kl_weight']
    >>> args = parser.parse_args(["--nheads", "4", "--image-size", "96", "128", "--cameras", "top,left"])
    >>> config_kwargs(args, (PolicyConfig, ACTConfig))
    {'nheads': 4, 'cameras': ['top', 'left'], 'image_size': [96, 128]}
    >>> " ".join(parser.format_help().split()).count("decoder layers (default 1; diffusion: 4)")
    1
"""
from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from typing import Any, Iterable, Sequence, Union

from sril_trl.cli.common import image_size_arg
from sril_trl.errors import UserError

__all__ = ["add_config_arguments", "config_kwargs", "config_fields", "flag_name"]


def flag_name(name: str) -> str:
    """The flag of field ``name``: ``--kebab-case``."""
    return "--" + name.replace("_", "-")


def _classes(configs) -> tuple[type, ...]:
    return tuple(configs) if isinstance(configs, (list, tuple)) else (configs,)


def config_fields(configs, *, only: Iterable[str] | None = None, skip: Iterable[str] = ()) -> dict[str, list]:
    """Field name -> ``[(class, field, annotation), ...]`` of the dataclasses ``configs`` (a class or a sequence;
    the first class's field first), in the order of ``only`` (default: the order they first appear), less
    ``skip``. A name of ``only`` that no class has is a ``ValueError``."""
    out: dict[str, list] = {}
    for cls in _classes(configs):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if f.name not in skip:
                out.setdefault(f.name, []).append((cls, f, hints[f.name]))
    if only is None:
        return out
    only = list(only)
    missing = [name for name in only if name not in out and name not in skip]
    if missing:
        raise ValueError(f"no field {missing} in {[c.__name__ for c in _classes(configs)]}")
    return {name: out[name] for name in only if name in out}


def _base_type(annotation):
    """``X`` of ``X | None`` (``Optional[X]``); the annotation itself otherwise."""
    if typing.get_origin(annotation) in (Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        return args[0] if len(args) == 1 else str
    return annotation


def _kind(annotation) -> str:
    base = _base_type(annotation)
    if typing.get_origin(base) is tuple:
        args = typing.get_args(base)
        return "pair" if args == (int, int) else "list"
    return {bool: "bool", int: "int", float: "float"}.get(base, "str")


def _show(value, kind: str) -> str:
    if kind == "pair":
        return "x".join(str(v) for v in value)
    if kind == "list":
        return ",".join(str(v) for v in value)
    return str(value)


def _help(entries: list, kind: str, default_text: str | None, given_default) -> str:
    cls, f, _ = entries[0]
    text = f.metadata.get("help", "") + ("; HxW, or the older form H W" if kind == "pair" else "")
    if given_default is not None:
        return f"{text} (default {_show(given_default, kind)})"
    if default_text is None and f.metadata.get("default_text") is None and f.default is None:
        return text
    shown = default_text or f.metadata.get("default_text") or _show(f.default, kind)
    others = [f"{getattr(c, 'preset', None) or c.__name__}: {_show(g.default, kind)}" for c, g, _ in entries[1:]
              if g.default != f.default and default_text is None]
    return f"{text} (default {'; '.join([shown, *others])})"


def add_config_arguments(parser, configs, *, only: Iterable[str] | None = None, skip: Iterable[str] = (),
                         defaults: dict[str, Any] | None = None,
                         default_text: dict[str, str] | None = None) -> list[str]:
    """Add a flag per field of ``configs`` (a dataclass or a sequence of them, merged by field name) to
    ``parser`` (or an argument group); returns the dests.

    Args:
        only, skip: the fields to add (default: all) and those to leave out.
        defaults: argparse defaults of some flags (the others default to ``None``: "not given").
        default_text: the default as the help shows it, where the command's differs from the field's (e.g.
            ``{"cameras": "the dataset's"}``).
    """
    defaults, default_text = defaults or {}, default_text or {}
    dests = []
    for name, entries in config_fields(configs, only=only, skip=skip).items():
        _, f, annotation = entries[0]
        kind = _kind(annotation)
        kwargs: dict[str, Any] = {"dest": name, "default": defaults.get(name),
                                  "help": _help(entries, kind, default_text.get(name), defaults.get(name))}
        if kind == "bool":
            kwargs["action"] = "store_true"
        else:
            if kind in ("int", "float"):
                kwargs["type"] = int if kind == "int" else float
            if kind in ("pair", "list"):
                kwargs["nargs"] = "+"
            for key in ("choices", "metavar"):
                if key in f.metadata:
                    kwargs[key] = f.metadata[key]
        parser.add_argument(flag_name(name), **kwargs)
        dests.append(name)
    return dests


def _convert(value, kind: str):
    if kind == "pair" and isinstance(value, list):
        try:
            return list(image_size_arg(value))
        except argparse.ArgumentTypeError as err:
            raise UserError(str(err)) from None
    if kind == "list" and isinstance(value, list):
        return [part for v in value for part in v.split(",") if part]
    return value


def config_kwargs(args: argparse.Namespace, configs, *, only: Sequence[str] | None = None,
                  skip: Iterable[str] = ()) -> dict:
    """The settings of ``configs``' fields given on the command line (the flags whose value is not ``None``),
    in field order; ``tuple`` fields as lists (``HxW`` pairs parsed: a bad one is a
    :class:`~sril_trl.errors.UserError`)."""
    out = {}
    for name, entries in config_fields(configs, only=only, skip=skip).items():
        value = getattr(args, name, None)
        if value is not None:
            out[name] = _convert(value, _kind(entries[0][2]))
    return out
