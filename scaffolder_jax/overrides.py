"""Dotted overrides of nested frozen dataclasses: ``rssm.deter=64``, ``agent.actor_opt.lr``.

The one parser of overrides: the learner's configs (``dreamer.config.apply_overrides``, typed
values) and the command line (``experiments.settings.apply_dotted``, text parsed by each
field's type) both replace fields through :func:`replace_dotted`.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Callable

import yaml


def parse_bool(text: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"{text!r} is not a bool (use true/false)")


def parse_int(text: str) -> int:
    try:
        return int(text.replace("_", ""))
    except ValueError:
        pass
    try:
        value = float(text)            # accept 1e6
    except ValueError:
        value = math.nan
    if not value.is_integer():
        raise ValueError(f"{text!r} is not an integer")
    return int(value)


def parse_typed(text: str, hint):
    """Parse ``text`` as a value of type ``hint`` (a resolved annotation)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.strip().lower() in ("none", "null"):
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return parse_typed(text, option)
            except (ValueError, TypeError) as error:
                errors.append(str(error))
        raise ValueError(f"{text!r} matches none of {hint}: {'; '.join(errors)}")
    if origin is typing.Literal:
        if text not in [str(a) for a in args]:
            raise ValueError(f"{text!r} is not one of {list(args)}")
        return next(a for a in args if str(a) == text)
    if origin is tuple or hint is tuple:
        element = args[0] if args else None
        if text.strip().startswith("["):  # a YAML list, as a --config file's list is passed
            try:
                items = yaml.safe_load(text)
            except yaml.YAMLError:
                items = None
            if not isinstance(items, list):
                raise ValueError(f"{text!r} is not a list")
            return tuple(parse_typed(str(item), element) if element else item for item in items)
        items = [item.strip() for item in text.split(",") if item.strip()]
        return tuple(parse_typed(item, element) if element else yaml.safe_load(item)
                     for item in items)
    if hint is bool:
        return parse_bool(text)
    if hint is int:
        return parse_int(text)
    if hint is float:
        return float(text)
    if hint is str:
        return text
    if hint is Any or hint is None:
        # Untyped fields (e.g. key selections "target"/"full" or a list of keys): YAML.
        return yaml.safe_load(text) if isinstance(text, str) else text
    raise TypeError(f"cannot parse a value of type {hint}")


def _field_hints(node) -> dict:
    return typing.get_type_hints(type(node))


def replace_dotted(tree, dotted: str, value, parse: Callable[[str, Any], Any] | None = None,
                   label: str | None = None):
    """``tree`` with the field at ``dotted`` replaced by ``value``; with ``parse`` a string
    value is first parsed by the field's type annotation (``parse(text, hint)``). ValueError,
    naming the override as ``label`` (default ``dotted``) and the valid fields, where the path
    names no field or a group of fields, the text does not parse, or a config's own validation
    refuses the value."""
    label = label or dotted
    path = dotted.split(".")
    node, nodes = tree, []
    for depth, name in enumerate(path):
        if not dataclasses.is_dataclass(node):
            where = ".".join(path[:depth])
            raise ValueError(f"override {label}: {where} is a value, not a group of fields")
        names = [f.name for f in dataclasses.fields(node)]
        if name not in names:
            where = ".".join(path[:depth]) or "the top level"
            raise ValueError(f"override {label}: unknown field {name!r} in {where}; valid "
                             f"fields: {', '.join(names)}")
        nodes.append(node)
        node = getattr(node, name)
    if dataclasses.is_dataclass(node):
        names = ", ".join(f.name for f in dataclasses.fields(node))
        raise ValueError(f"override {label}: a group of fields, set one of: {names}")
    if parse is not None and isinstance(value, str):
        hint = typing.get_type_hints(type(nodes[-1]))[path[-1]]
        try:
            value = parse(value, hint)
        except (ValueError, TypeError) as error:
            raise ValueError(f"override {label}={value}: {error}") from None
    try:
        for parent, name in zip(reversed(nodes), reversed(path)):
            value = dataclasses.replace(parent, **{name: value})
    except ValueError as error:  # a config's own validation (e.g. unroll >= 1)
        raise ValueError(f"override {label}: {error}") from None
    return value
