"""Model calls of one shape, so that a row's result does not depend on the rows that came with it.

A matrix product's rounding on CPU (and GPU) depends on its shape: the same row computed in a call of 3 rows
and in a call of 16 can differ in the last bit, and closed-loop driving amplifies that into another
trajectory. Padding every call to a fixed row count removes the dependence; the deterministic modes of the
encoder, the student and the expert use it.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def in_fixed_calls(x: torch.Tensor, call_rows: int, fn: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``fn`` over ``x`` [N, ...] in calls of exactly ``call_rows`` rows (the last padded with zeros), the
    results cut back to N rows; ``call_rows`` 0: one call of all N rows."""
    if not call_rows:
        return fn(x)
    pad = (-len(x)) % call_rows
    padded = torch.cat([x, x.new_zeros((pad, *x.shape[1:]))]) if pad else x
    return torch.cat([fn(chunk) for chunk in padded.split(call_rows)])[: len(x)]
