"""Model calls of one shape, so that a row's result does not depend on the rows that came with it.

A matrix product's rounding on CPU (and GPU) depends on its shape: the same row computed in a call of 3 rows
and in a call of 16 can differ in the last bit, and closed-loop driving amplifies that into another
trajectory. Padding every call to a fixed row count removes the dependence; the deterministic modes of the
encoder, the student and the expert use it.

A fixed row count is not yet a fixed call: the memory layout of the input is part of what picks a kernel. A
padded chunk built by ``torch.cat`` is contiguous NCHW while an unpadded slice of channels-last pixels is not,
and on an AVX2 CPU the patch convolution rounds the two differently (shared/notes/determinism.md). So every
call's input goes through :func:`call_input`, which gives one shape *and* one layout, padded or not.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported where it runs: importing this module stays cheap
    import torch


def call_input(x: torch.Tensor, rows: int) -> torch.Tensor:
    """``x`` [1 <= n <= rows, ...] as the input of one fixed call: padded to exactly ``rows`` rows with copies
    of its last row and contiguous in the default (row-major) layout, whatever layout ``x`` came in.

    The pad's values do not change a real row's result (that is what a fixed call is for); copies of a real
    row are valid input for every model (a zero ViLT pixel mask is not: it sizes the image to nothing). The
    layout does change the result, so it is fixed here."""
    import torch

    if not 1 <= len(x) <= rows:
        raise ValueError(f"a fixed call takes 1 to {rows} rows, got {len(x)}")
    if len(x) < rows:
        x = torch.cat([x, x[-1:].expand(rows - len(x), *x.shape[1:])])
    return x.contiguous()


def in_fixed_calls(x: torch.Tensor, call_rows: int, fn: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """``fn`` over ``x`` [N, ...] in calls of exactly ``call_rows`` rows (the last one padded), each
    through :func:`call_input`, the results cut back to N rows; ``call_rows`` 0: one call of all N rows."""
    import torch

    if not call_rows:
        return fn(x)
    parts = []
    for start in range(0, len(x), call_rows):
        chunk = x[start : start + call_rows]
        parts.append(fn(call_input(chunk, call_rows))[: len(chunk)])
    return torch.cat(parts)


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
