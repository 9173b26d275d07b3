"""Reading a logdir's ``config.yaml`` that may be damaged, truncated or hostile.

What the run writes is plain YAML (``yaml.safe_dump`` of dicts, lists and scalars): no anchors,
no aliases, a few kilobytes. Anything else was not written by a run, so it is refused with one
message instead of trusted: aliases in particular, since a few hundred bytes of nested aliases
expand to gigabytes (a "billion laughs" document).
"""

from __future__ import annotations

import pathlib

import yaml

MAX_CONFIG_BYTES = 1 << 20   # a run's config.yaml is a few kB; 1 MiB leaves room for any task


class DamagedConfig(ValueError):
    """The file is not a config a run wrote; the message says what is wrong with it."""


class _NoAliasLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses anchors' aliases before expanding any of them."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            mark = self.peek_event().start_mark
            raise DamagedConfig(f"holds a YAML alias (line {mark.line + 1}), which no run "
                                f"writes")
        return super().compose_node(parent, index)


def parse_mapping(text: str) -> dict:
    """The mapping ``text`` holds (an empty file is an empty mapping)."""
    try:
        data = yaml.load(text, Loader=_NoAliasLoader)  # noqa: S506 - a safe loader, no aliases
    except yaml.YAMLError as error:
        where = getattr(error, "problem_mark", None)
        line = f" at line {where.line + 1}" if where is not None else ""
        problem = getattr(error, "problem", None) or type(error).__name__
        raise DamagedConfig(f"is not valid YAML ({problem}{line})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise DamagedConfig(f"holds a {type(data).__name__}, not a mapping of settings")
    return data


def load_mapping(path: str | pathlib.Path) -> dict:
    """The mapping in the file at ``path``; :class:`DamagedConfig` where it is unreadable,
    too large, not UTF-8, not YAML, uses aliases or is not a mapping."""
    path = pathlib.Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_CONFIG_BYTES:
            raise DamagedConfig(f"is {size:,} bytes, far more than any run's config "
                                f"(at most {MAX_CONFIG_BYTES:,})")
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as error:
        raise DamagedConfig(f"is not UTF-8 text (byte {error.start})") from None
    except OSError as error:
        raise DamagedConfig(f"cannot be read ({error.strerror or error})") from None
    return parse_mapping(text)


def load_mapping_or_warn(path: str | pathlib.Path, warn) -> dict:
    """The mapping at ``path``, or ``{}`` where the file is missing or damaged (``warn`` gets
    one line saying so): for readers of finished runs, which can do without a config."""
    path = pathlib.Path(path)
    if not path.exists():
        return {}
    try:
        return load_mapping(path)
    except DamagedConfig as error:
        warn(f"warning: {path} {error}; read as if it were missing")
        return {}
