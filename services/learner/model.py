"""Behaviour-cloning policy: an MLP from a VLM embedding to two wheel commands in [-1, 1].

The network standardises its input with a per-dimension mean and standard deviation fitted on the
training set. Both are registered buffers, so they are saved with the weights and a loaded policy sees
its inputs exactly as it did in training. Standardisation matters here: an embedding from a random or
weak encoder can carry the useful signal (which sphere, left or right) in differences that are tiny next
to the variance of other dimensions, and an unscaled MLP trained with Adam at lr 1e-3 barely sees them.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
import torch
from torch import nn

from vlnav.common.fixed_calls import in_fixed_calls
from vlnav.services.learner.config import DEFAULT_HIDDEN_SIZES

logger = logging.getLogger(__name__)

ACTION_DIM = 2

# Dimensions whose training std is below this are left unscaled (std treated as 1) rather than divided
# by a tiny number: a constant dimension in training (a dead unit of the encoder) would otherwise turn
# float noise at inference time into huge inputs. Same rule as scikit-learn's StandardScaler.
STD_FLOOR = 1e-6

MAX_CONTEXT = 64
"""The most embeddings one input row may stack."""

# Rows per chunk when fitting the standardiser, so that 150k x 1152 float32 embeddings never need a
# float64 copy of the whole array.
_FIT_CHUNK_ROWS = 8192


class BCPolicy(nn.Module):
    """MLP policy ``embedding [N, K * D] -> action [N, 2]`` with tanh output and input standardisation.

    Args:
        in_dim: embedding size D.
        context: K, the embeddings per input row: the current one, then the K - 1 before it in the episode
            (services/learner/context.py); 1, the paper's student, sees the current one only.
        hidden_sizes: width of each hidden ReLU layer, input to output (may be empty: a linear policy).
        out_dim: action size (2 wheel commands).
        standardize: subtract ``input_mean`` and divide by ``input_std`` before the first layer.
            The buffers exist either way, so the checkpoint format does not depend on this flag.
    """

    # Registered buffers (register_buffer below), declared for the type checker: nn.Module's __getattr__
    # would make them Tensor | Module.
    input_mean: torch.Tensor
    input_std: torch.Tensor

    def __init__(
        self,
        in_dim: int,
        hidden_sizes: Sequence[int] = DEFAULT_HIDDEN_SIZES,
        out_dim: int = ACTION_DIM,
        standardize: bool = True,
        context: int = 1,
    ) -> None:
        super().__init__()
        if isinstance(in_dim, bool) or not isinstance(in_dim, int) or in_dim < 1:
            raise ValueError(f"in_dim must be a positive int, got {in_dim!r}")
        if isinstance(context, bool) or not isinstance(context, int) or not 1 <= context <= MAX_CONTEXT:
            raise ValueError(f"context must be an int in [1, {MAX_CONTEXT}], got {context!r}")
        if isinstance(out_dim, bool) or not isinstance(out_dim, int) or out_dim < 1:
            raise ValueError(f"out_dim must be a positive int, got {out_dim!r}")
        hidden = tuple(hidden_sizes)
        for h in hidden:
            if isinstance(h, bool) or not isinstance(h, int) or h < 1:
                raise ValueError(f"hidden_sizes must be positive ints, got {hidden_sizes!r}")
        self.in_dim = in_dim
        self.context = context
        self.width = in_dim * context
        """Columns of an input row: ``context`` embeddings side by side."""
        self.hidden_sizes = hidden
        self.out_dim = out_dim
        self.standardize = bool(standardize)

        layers: list[nn.Module] = []
        width = self.width
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers += [nn.Linear(width, out_dim), nn.Tanh()]
        self.net = nn.Sequential(*layers)
        self.register_buffer("input_mean", torch.zeros(self.width))
        self.register_buffer("input_std", torch.ones(self.width))

    @property
    def device(self) -> torch.device:
        return self.input_mean.device

    def fit_standardizer(self, x: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Set ``input_mean`` / ``input_std`` from the rows ``x[rows]`` (all rows when ``rows`` is None).

        Accumulates in float64 over chunks, so the result is accurate and memory stays bounded.
        """
        if x.ndim != 2 or x.shape[1] != self.width:
            raise ValueError(f"expected embeddings of shape [N, {self.width}], got {x.shape}")
        idx = np.arange(x.shape[0]) if rows is None else np.asarray(rows)
        if idx.size == 0:
            raise ValueError("cannot fit the standardiser on zero rows")
        total = np.zeros(self.width, dtype=np.float64)
        for start in range(0, idx.size, _FIT_CHUNK_ROWS):
            total += x[idx[start : start + _FIT_CHUNK_ROWS]].sum(axis=0, dtype=np.float64)
        mean = total / idx.size
        # Second pass on deviations: the one-pass sum-of-squares formula loses the tiny variances that
        # this standardiser exists to rescue.
        sq = np.zeros(self.width, dtype=np.float64)
        for start in range(0, idx.size, _FIT_CHUNK_ROWS):
            dev = x[idx[start : start + _FIT_CHUNK_ROWS]].astype(np.float64) - mean
            sq += np.einsum("ij,ij->j", dev, dev)
        std = np.sqrt(sq / idx.size)
        n_flat = int(np.count_nonzero(std < STD_FLOOR))
        if n_flat:
            logger.info("%d of %d input dimensions are constant in training; left unscaled", n_flat, self.width)
        std = np.where(std < STD_FLOOR, 1.0, std)
        with torch.no_grad():
            self.input_mean.copy_(torch.from_numpy(mean.astype(np.float32)))
            self.input_std.copy_(torch.from_numpy(std.astype(np.float32)))

    def refit_standardizer(self, x: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Refit the standardiser on new data without changing what the network computes.

        The online learner's data drifts while it trains. Swapping in a new mean and std under trained
        weights would shift every input; instead the first linear layer absorbs the change exactly:
        with z = (x - m) / s, W z + b equals W' z' + b' for W' = W * s'/s (per column) and
        b' = b + W ((m' - m) / s). Only the optimiser's moment estimates see a change of basis.
        """
        first = cast(nn.Linear, self.net[0])  # __init__ puts a Linear first; Sequential types its items Module
        old_mean = self.input_mean.detach().clone().double()
        old_std = self.input_std.detach().clone().double()
        self.fit_standardizer(x, rows)
        if not self.standardize:
            return
        new_mean = self.input_mean.detach().double()
        new_std = self.input_std.detach().double()
        with torch.no_grad():
            w = first.weight.detach().double()
            first.bias.copy_((first.bias.double() + w @ ((new_mean - old_mean) / old_std)).float())
            first.weight.copy_((w * (new_std / old_std)[None, :]).float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.standardize:
            x = (x - self.input_mean) / self.input_std
        return self.net(x)

    def act(self, emb: np.ndarray, call_rows: int = 0) -> np.ndarray:
        """Actions for a batch of embeddings: ``emb`` [N, K * D] float -> [N, 2] float32 in [-1, 1].

        ``call_rows`` > 0 runs the network on calls of exactly that many rows (padded with zeros), so a row's
        action does not depend on which rows came with it (a matrix product's rounding depends on its shape).

        Raises:
            ValueError: ``emb`` is not a 2-D floating numpy array with D columns, or has NaN/inf.
        """
        if not isinstance(emb, np.ndarray):
            raise ValueError(f"emb must be a numpy array, got {type(emb).__name__}")
        if emb.ndim != 2 or emb.shape[1] != self.width:
            hint = " (a single embedding needs emb[None])" if emb.ndim == 1 else ""
            raise ValueError(f"emb must have shape [N, {self.width}], got {emb.shape}{hint}")
        if not np.issubdtype(emb.dtype, np.floating):
            raise ValueError(f"emb must be a floating array (float32), got dtype {emb.dtype}")
        if not np.isfinite(emb).all():
            raise ValueError(f"emb contains {int(np.count_nonzero(~np.isfinite(emb)))} NaN/inf values")
        x = np.ascontiguousarray(emb, dtype=np.float32)
        if not x.flags.writeable:  # decoded messages are read-only views; torch wants to own writable memory
            x = x.copy()
        xt = torch.from_numpy(x).to(self.device)
        was_training = self.training
        self.eval()
        try:
            with torch.inference_mode():
                out = in_fixed_calls(xt, call_rows, self)
        finally:
            self.train(was_training)
        return out.to("cpu").numpy().astype(np.float32, copy=False)

    def architecture(self) -> dict[str, Any]:
        """The constructor arguments, JSON-ready (what a checkpoint's config records)."""
        return {
            "embedding_dim": self.in_dim,
            "hidden_sizes": list(self.hidden_sizes),
            "output_dim": self.out_dim,
            "standardize": self.standardize,
            "context": self.context,
        }
