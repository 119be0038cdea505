"""Model calls of one shape, so that a row's result does not depend on the rows that came with it.

A matrix product's rounding on CPU (and GPU) depends on its shape: the same row computed in a call of 3 rows
and in a call of 16 can differ in the last bit, and closed-loop driving amplifies that into another
trajectory. Padding every call to a fixed row count removes the dependence; the deterministic modes of the
encoder, the student and the expert use it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported where it runs: importing this module stays cheap
    import torch


def in_fixed_calls(x: torch.Tensor, call_rows: int, fn: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``fn`` over ``x`` [N, ...] in calls of exactly ``call_rows`` rows (the last padded with zeros), the
    results cut back to N rows; ``call_rows`` 0: one call of all N rows."""
    import torch

    if not call_rows:
        return fn(x)
    pad = (-len(x)) % call_rows
    padded = torch.cat([x, x.new_zeros((pad, *x.shape[1:]))]) if pad else x
    return torch.cat([fn(chunk) for chunk in padded.split(call_rows)])[: len(x)]


CUBLAS_WORKSPACE = ":4096:8"
"""cuBLAS's deterministic workspace setting (CUBLAS_WORKSPACE_CONFIG; PyTorch's reproducibility notes)."""


def deterministic_torch(device: str) -> None:
    """Make torch's kernels on ``device`` give the same bits every run: on a GPU, deterministic algorithms,
    TF32 off (its 10-bit mantissa rounds differently from float32), cuDNN's autotuner off (it may pick
    another kernel each run) and cuBLAS's fixed workspace. The CPU needs none of it: its kernels are
    deterministic for a fixed call shape and thread count, which the fixed calls above give."""
    import os

    import torch

    if not str(device).startswith("cuda"):
        return
    # Read when cuBLAS starts, so before the first matrix product on the GPU.
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", CUBLAS_WORKSPACE)
    torch.use_deterministic_algorithms(True)
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.backends.cudnn.benchmark = False
    torch.backends.cudnn.deterministic = True
