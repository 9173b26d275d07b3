"""Range checks every config shares: a field's valid range as data, checked on construction."""

from __future__ import annotations

import math

# A field's valid range: (test, what it means). Configs check themselves in ``__post_init__``,
# so a construction, a ``dataclasses.replace`` and a command-line override are all checked.
AT_LEAST_1 = (lambda v: v >= 1, "an integer >= 1")
# The run's counters (env steps, updates) and the step arguments of its programs are int32.
INT32_MAX = 2**31 - 1
# An env-step budget leaves room below INT32_MAX for a chunk's overshoot of it.
MAX_STEPS = 10**9
A_COUNT = (lambda v: 1 <= v <= INT32_MAX, f"an integer in [1, {INT32_MAX:_}]")
A_BUDGET = (lambda v: 1 <= v <= MAX_STEPS, f"an integer in [1, {MAX_STEPS:_}] (the run counts "
            f"env steps in int32)")
NON_NEGATIVE_COUNT = (lambda v: 0 <= v <= INT32_MAX, f"an integer in [0, {INT32_MAX:_}]")
POSITIVE = (lambda v: v > 0, "> 0")
NON_NEGATIVE = (lambda v: v >= 0, ">= 0")
FRACTION = (lambda v: 0 <= v <= 1, "in [0, 1]")
OPEN_FRACTION = (lambda v: 0 <= v < 1, "in [0, 1)")


def check_ranges(node, rules: dict) -> None:
    """Raise ValueError naming the first field of ``node`` outside its rule's range. A value
    that is not a number (or a bool where a number is wanted) fails too, and so do NaN and the
    infinities: no setting means anything at infinity, and each would fail later, in a compile
    or an update, instead of here."""
    for name, (valid, meaning) in rules.items():
        value = getattr(node, name)
        number = (isinstance(value, (int, float)) and not isinstance(value, bool)
                  and math.isfinite(value))
        if not number or not valid(value):
            raise ValueError(f"invalid config: {name} must be {meaning}, got {value!r}")
