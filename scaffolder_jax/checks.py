"""Range checks every config shares: a field's valid range as data, checked on construction."""

from __future__ import annotations

# A field's valid range: (test, what it means). Configs check themselves in ``__post_init__``,
# so a construction, a ``dataclasses.replace`` and a command-line override are all checked.
AT_LEAST_1 = (lambda v: v >= 1, "an integer >= 1")
POSITIVE = (lambda v: v > 0, "> 0")
NON_NEGATIVE = (lambda v: v >= 0, ">= 0")
FRACTION = (lambda v: 0 <= v <= 1, "in [0, 1]")
OPEN_FRACTION = (lambda v: 0 <= v < 1, "in [0, 1)")


def check_ranges(node, rules: dict) -> None:
    """Raise ValueError naming the first field of ``node`` outside its rule's range. A value
    that is not a number (or a bool where a number is wanted) fails too; NaN fails every rule."""
    for name, (valid, meaning) in rules.items():
        value = getattr(node, name)
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if not number or not valid(value):
            raise ValueError(f"invalid config: {name} must be {meaning}, got {value!r}")
