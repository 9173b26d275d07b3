"""Analytic matmul FLOP count of a JAX function, read off its jaxpr.

The count is exact for the program as written: every ``dot_general`` contributes
2 · (batch) · M · N · K and every ``conv_general_dilated`` 2 · (output elements) · (kernel
elements per output) — both forward and, when the function takes gradients, the backward
products that autodiff emits. Bodies of ``scan`` are multiplied by their trip count; ``cond``
takes its most expensive branch; ``while`` loops (unknown trip count) are counted once.
Elementwise work is ignored: achieved TFLOP/s then says how close the matrix units come to
their peak, which is what limits a Dreamer update at large model sizes.
"""

from __future__ import annotations

import math

import jax
from jax.extend import core as jex_core


def _dot_flops(eqn) -> float:
    lhs, rhs = (v.aval for v in eqn.invars[:2])
    (lhs_contract, _), (lhs_batch, _) = eqn.params["dimension_numbers"]
    contract = math.prod(lhs.shape[d] for d in lhs_contract)
    out = eqn.outvars[0].aval
    return 2.0 * math.prod(out.shape) * contract


def _conv_flops(eqn) -> float:
    lhs, rhs = (v.aval for v in eqn.invars[:2])
    out = eqn.outvars[0].aval
    dims = eqn.params["dimension_numbers"]
    # rhs spec: (out_feature_dim, in_feature_dim, *spatial)
    rhs_spec = dims.rhs_spec
    kernel_in = rhs.shape[rhs_spec[1]]
    kernel_spatial = math.prod(rhs.shape[d] for d in rhs_spec[2:])
    groups = eqn.params.get("feature_group_count", 1)
    del lhs, groups  # in-features per group already equal the kernel's in dim
    return 2.0 * math.prod(out.shape) * kernel_in * kernel_spatial


def _sub_jaxprs(eqn):
    for value in eqn.params.values():
        if isinstance(value, jex_core.ClosedJaxpr):
            yield value.jaxpr
        elif isinstance(value, jex_core.Jaxpr):
            yield value
        elif isinstance(value, (tuple, list)):
            for item in value:
                if isinstance(item, jex_core.ClosedJaxpr):
                    yield item.jaxpr
                elif isinstance(item, jex_core.Jaxpr):
                    yield item


def jaxpr_flops(jaxpr) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += _dot_flops(eqn)
        elif name == "conv_general_dilated":
            total += _conv_flops(eqn)
        elif name == "scan":
            total += eqn.params["length"] * jaxpr_flops(eqn.params["jaxpr"].jaxpr)
        elif name == "cond":
            total += max(jaxpr_flops(branch.jaxpr) for branch in eqn.params["branches"])
        else:
            total += sum(jaxpr_flops(sub) for sub in _sub_jaxprs(eqn))
    return total


def count_flops(fn, *args, **kwargs) -> float:
    """Matmul + convolution FLOPs of one call of ``fn(*args, **kwargs)``."""
    closed = jax.make_jaxpr(fn)(*args, **kwargs)
    return jaxpr_flops(closed.jaxpr)
