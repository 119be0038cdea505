"""Online behaviour cloning: a bounded replay buffer of joined samples, optimiser steps, policy snapshots.

No bus here (services/learner/service.py feeds it), so tests drive it directly. The buffer is a ring:
when full the oldest samples are overwritten. Episodes whose global index is a multiple of
``val_every_n_episodes`` go to a separate validation ring, never to training, so the reported validation
loss is measured on whole unseen episodes like offline training's episode split.
"""

from __future__ import annotations

import logging
import math
import time
import uuid
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from vlnav.common import __version__
from vlnav.services.learner.config import LearnerConfig
from vlnav.services.learner.joiner import JoinedBatch
from vlnav.services.learner.model import ACTION_DIM, BCPolicy

logger = logging.getLogger(__name__)

_INITIAL_ROWS = 4096
_VAL_CHUNK_ROWS = 8192
_LAG_SAMPLES = 4096


class Stream(NamedTuple):
    """What a policy learns from: the encoder model, the embedding kind and the embedding size."""

    model: str
    embedding_kind: str
    dim: int

    def __str__(self) -> str:
        return f"{self.model}/{self.embedding_kind} dim {self.dim}"


class RingBuffer:
    """Fixed-capacity arrays of (embedding, action, episode, ready time); grows by doubling up to ``capacity``."""

    def __init__(self, capacity: int, dim: int) -> None:
        self.capacity = capacity
        self.dim = dim
        n = min(capacity, _INITIAL_ROWS)
        self.x = np.empty((n, dim), np.float32)
        self.y = np.empty((n, ACTION_DIM), np.float32)
        self.episodes = np.empty(n, np.int64)
        self.t_ready_ns = np.empty(n, np.int64)
        self.size = 0
        self._next = 0
        self.added = 0

    def add(self, x: np.ndarray, y: np.ndarray, episodes: np.ndarray, t_ready_ns: int) -> None:
        n = len(x)
        if n > self.capacity:  # only the newest rows fit
            x, y, episodes = x[-self.capacity :], y[-self.capacity :], episodes[-self.capacity :]
            n = self.capacity
        self._grow(self.size + n)
        idx = (self._next + np.arange(n)) % len(self.x)
        self.x[idx], self.y[idx], self.episodes[idx], self.t_ready_ns[idx] = x, y, episodes, t_ready_ns
        self._next = (self._next + n) % len(self.x)
        self.size = min(self.size + n, len(self.x))
        self.added += n

    def _grow(self, needed: int) -> None:
        n = len(self.x)
        if needed <= n or n >= self.capacity:
            return
        new_n = min(self.capacity, max(needed, 2 * n))
        # Before the first wrap-around the rows are 0..size-1 in order, so a plain copy keeps the ring valid.
        for name in ("x", "y", "episodes", "t_ready_ns"):
            old = getattr(self, name)
            new = np.empty((new_n, *old.shape[1:]), old.dtype)
            new[: self.size] = old[: self.size]
            setattr(self, name, new)
        self._next = self.size

    def newest_ready_ns(self) -> int:
        return int(self.t_ready_ns[(self._next - 1) % len(self.x)]) if self.size else 0


def warm_up() -> None:
    """Pay torch's one-time costs now: the first optimiser a process builds imports torch._dynamo (2.2 s on
    an idle core, 8.5 s on the loaded 2-core test host). Paid at the first batch instead, it held a learner
    stopped by SIGTERM for longer than 5 s."""
    layer = nn.Linear(2, 2)
    opt = torch.optim.Adam(layer.parameters(), lr=1e-3)
    loss = layer(torch.zeros(1, 2)).sum()
    loss.backward()
    opt.step()


class OnlineTrainer:
    """Trains a :class:`BCPolicy` from joined batches as they arrive; see the module docstring."""

    def __init__(self, cfg: LearnerConfig) -> None:
        self.cfg = cfg
        self.instance = uuid.uuid4().hex[:12]
        """Tells this learner's versions apart from a restarted learner's (students accept either)."""
        self.stream: Stream | None = None
        """What the policy learns from, fixed by the first rows (or the initial checkpoint)."""
        self.model: BCPolicy | None = None
        self.train_buf: RingBuffer | None = None
        self.val_buf: RingBuffer | None = None
        self.steps = 0
        self.version = 0
        self.last_loss = math.nan
        self.last_val_loss: float | None = None
        self.rejected_rows = 0
        self.rows_received = 0
        """Rows taken from the stream (the bus), not counting prefilled ones."""
        self.prefilled_rows = 0
        self.initialised_from: str | None = None
        """The checkpoint the policy started from (``initialise``), None for random weights."""
        self._init_meta: dict[str, Any] = {}
        self._budget_rows = 0
        """Training rows that give budget: streamed ones, and prefilled ones unless initialised."""
        self._device = torch.device(cfg.device)
        self._rng = np.random.default_rng(cfg.seed)
        self._optimizer: torch.optim.Optimizer | None = None
        self._loss_fn = nn.MSELoss()
        self._join_lag_ms: list[float] = []
        self._policy_lag_ms: list[float] = []
        self._step_time_s = 0.0
        self.t_last_sample = time.monotonic()

    # --- start ------------------------------------------------------------------------------------

    def initialise(self, model: BCPolicy, meta: dict[str, Any], source: str) -> None:
        """Start from a trained policy (a checkpoint's ``load_checkpoint``): its weights, standardiser and
        architecture, and its encoder, kind and size, which every streamed batch must then match.

        Raises:
            ValueError: the policy has memory (context > 1; the online learner keeps one embedding per row).
        """
        if model.context != 1:
            raise ValueError(f"{source}: a policy with context {model.context}; the online learner trains context 1")
        if self.model is not None:
            raise RuntimeError("initialise before any data")
        self._start(Stream(meta["model"], meta["embedding_kind"], model.in_dim), model=model)
        self.initialised_from = source
        self._init_meta = {k: meta[k] for k in ("instruction_update",) if meta.get(k) is not None}

    def prefill(self, x: np.ndarray, y: np.ndarray, episodes: np.ndarray, model: str, embedding_kind: str) -> int:
        """Put recorded (embedding, expert action) rows into the buffers before the stream starts; they count
        toward the training budget only when the policy was not initialised from a checkpoint. Returns rows.

        Raises:
            ValueError: the rows come from another encoder, kind or size than the policy's.
        """
        rows = Stream(model, embedding_kind, x.shape[1])
        if self.stream is None:
            self._start(rows)
        if rows != self.stream:
            raise ValueError(f"prefill rows of {rows}: this learner trains on {self.stream}")
        train_rows = self._put(np.asarray(x, np.float32), np.asarray(y, np.float32), np.asarray(episodes, np.int64), 0)
        self.prefilled_rows += len(x)
        if self.initialised_from is None:
            self._budget_rows += train_rows
        return len(x)

    # --- data ------------------------------------------------------------------------------------

    def add(self, batch: JoinedBatch, t_now_ns: int | None = None) -> int:
        """Put a joined batch's rows into the buffers; returns rows accepted (0 when it is refused).

        The first batch fixes the encoder model id, kind and embedding size; batches of another encoder
        are refused (one policy cannot learn from two embedding spaces) and counted in ``rejected_rows``.
        """
        emb = batch.embedded
        n = len(emb.env_ids)
        rows = Stream(emb.model, emb.kind, emb.emb.shape[1])
        if self.stream is None:
            self._start(rows)
        if rows != self.stream:
            if self.rejected_rows == 0:
                logger.error("refusing embeddings of %s: this learner trains on %s", rows, self.stream)
            self.rejected_rows += n
            return 0
        self._budget_rows += self._put(emb.emb, batch.actions, emb.episodes, batch.t_ready_ns)
        self.rows_received += n
        self.t_last_sample = time.monotonic()
        now_ns = time.time_ns() if t_now_ns is None else t_now_ns
        _keep(self._join_lag_ms, (now_ns - batch.t_ready_ns) / 1e6)
        return n

    def _put(self, x: np.ndarray, y: np.ndarray, episodes: np.ndarray, t_ready_ns: int) -> int:
        """Rows into the training and validation rings; returns the training rows."""
        is_val = self._is_val(episodes)
        for buf, rows in ((self.train_buf, ~is_val), (self.val_buf, is_val)):
            assert buf is not None  # _start made both rings before any rows come
            if rows.any():
                buf.add(x[rows], y[rows], episodes[rows], t_ready_ns)
        return int(np.count_nonzero(~is_val))

    def _is_val(self, episodes: np.ndarray) -> np.ndarray:
        if self.cfg.val_every_n_episodes == 0:
            return np.zeros(len(episodes), bool)
        return episodes % self.cfg.val_every_n_episodes == 0

    def _start(self, stream: Stream, model: BCPolicy | None = None) -> None:
        self.stream, dim = stream, stream.dim
        if model is not None:
            self.model = model
        else:
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.cfg.seed)
                self.model = BCPolicy(dim, self.cfg.hidden_sizes, ACTION_DIM, standardize=self.cfg.standardize)
        self.model.to(self._device)
        self._optimizer = torch.optim.Adam(self.model.parameters(), lr=self.cfg.lr)
        self.train_buf = RingBuffer(self.cfg.buffer_rows, dim)
        self.val_buf = RingBuffer(self.cfg.val_rows, dim)
        logger.info("learning from %s", stream)

    # --- training --------------------------------------------------------------------------------

    def can_step(self) -> bool:
        """Enough data, and the training budget (``steps_per_sample``) not used up."""
        assert self.cfg.min_samples is not None  # LearnerConfig.__post_init__ fills it
        if self.train_buf is None or self.train_buf.size < self.cfg.min_samples:
            return False
        if self.cfg.max_steps and self.steps >= self.cfg.max_steps:
            return False
        budget = self.steps_budget()
        return budget is None or self.steps < budget

    def steps_budget(self) -> int | None:
        """Optimiser steps the rows so far allow (``steps_per_sample``); None: unlimited."""
        if self.cfg.steps_per_sample == 0:
            return None
        return math.ceil(self.cfg.steps_per_sample * self._budget_rows / self.cfg.batch_size)

    def step(self) -> float:
        """One Adam step on a uniform minibatch of the training buffer; returns its loss."""
        # can_step said yes, so the first rows have started the model, its optimiser and the rings.
        assert self.model is not None and self._optimizer is not None and self.train_buf is not None
        if self.steps == 0 and self.cfg.standardize and self.initialised_from is None:
            self.model.fit_standardizer(self.train_buf.x[: self.train_buf.size])
        t0 = time.perf_counter()
        for group in self._optimizer.param_groups:
            group["lr"] = self.lr()
        rows = self._rng.integers(0, self.train_buf.size, self.cfg.batch_size)
        xb = torch.from_numpy(self.train_buf.x[rows]).to(self._device)
        yb = torch.from_numpy(self.train_buf.y[rows]).to(self._device)
        self.model.train()
        loss = self._loss_fn(self.model(xb), yb)
        self._optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self._optimizer.step()
        self.last_loss = loss.item()
        self._step_time_s += time.perf_counter() - t0
        self.steps += 1
        return self.last_loss

    def lr(self) -> float:
        factor = max(self.cfg.lr_final_fraction, 0.5 ** (self.steps / self.cfg.lr_half_life_steps))
        return self.cfg.lr * factor

    def should_publish(self) -> bool:
        return self.steps > 0 and self.steps % self.cfg.publish_every_steps == 0

    def val_loss(self) -> float | None:
        if self.val_buf is None or self.val_buf.size == 0:
            return None
        assert self.model is not None  # started with the rings
        self.model.eval()
        total = 0.0
        with torch.inference_mode():
            n = self.val_buf.size  # the arrays are longer than what has been filled
            for start in range(0, n, _VAL_CHUNK_ROWS):
                stop = min(start + _VAL_CHUNK_ROWS, n)
                x = torch.from_numpy(self.val_buf.x[start:stop]).to(self._device)
                y = torch.from_numpy(self.val_buf.y[start:stop]).to(self._device)
                total += torch.sum((self.model(x) - y) ** 2).item()
        return total / (self.val_buf.size * ACTION_DIM)

    # --- snapshots -------------------------------------------------------------------------------

    def snapshot(self, final: bool = False) -> tuple[BCPolicy, dict[str, Any]]:
        """The next policy version: a CPU copy of the model and its checkpoint meta.

        ``final`` leaves it out of the policy-lag figures: the last update comes after the stream went
        quiet, so its age says how long the learner waited, not how far it lagged.

        The standardiser is refitted on the current training buffer first, with the first layer
        compensated (BCPolicy.refit_standardizer), so later data changes no input scale unnoticed.
        """
        if self.model is None:
            raise RuntimeError("no data yet: nothing to snapshot")
        # _start set them with the model.
        assert self.stream is not None and self.train_buf is not None and self.val_buf is not None
        if self.model.standardize and self.train_buf.size:
            self.model.refit_standardizer(self.train_buf.x[: self.train_buf.size])
        self.last_val_loss = self.val_loss()
        self.version += 1
        policy = BCPolicy(self.stream.dim, self.model.hidden_sizes, ACTION_DIM, standardize=self.model.standardize)
        policy.load_state_dict({k: v.detach().to("cpu") for k, v in self.model.state_dict().items()})
        policy.eval()
        if self.train_buf.newest_ready_ns() and not final:  # prefilled rows carry no ready time
            _keep(self._policy_lag_ms, (time.time_ns() - self.train_buf.newest_ready_ns()) / 1e6)
        meta = {
            "model": self.stream.model,
            "embedding_kind": self.stream.embedding_kind,
            "profile": self.cfg.profile,
            "prompt_style": self.cfg.prompt_style,
            **self._init_meta,
            "vlnav_version": __version__,
            "policy_version": self.version,
            "training_data": {
                "source": f"online:{self.cfg.run}",
                "rows_received": self.rows_received,
                "prefilled_rows": self.prefilled_rows,
                "initialised_from": self.initialised_from,
                "train_rows_in_buffer": self.train_buf.size,
                "val_rows_in_buffer": self.val_buf.size,
                "steps": self.steps,
                "train_loss": None if math.isnan(self.last_loss) else self.last_loss,
                "val_loss": self.last_val_loss,
                "batch_size": self.cfg.batch_size,
                "lr": self.lr(),
            },
            "extra": {"learner_instance": self.instance, "learner": self.cfg.ident},
        }
        return policy, meta

    def stats(self) -> dict[str, Any]:
        """Counters and lag figures (ms percentiles) for the info queryable and the final summary."""
        return {
            "steps": self.steps,
            "policy_version": self.version,
            "rows_received": self.rows_received,
            "prefilled_rows": self.prefilled_rows,
            "steps_budget": self.steps_budget(),
            "rejected_rows": self.rejected_rows,
            "train_rows": 0 if self.train_buf is None else self.train_buf.size,
            "val_rows": 0 if self.val_buf is None else self.val_buf.size,
            "train_loss": None if math.isnan(self.last_loss) else self.last_loss,
            "val_loss": self.last_val_loss,
            "train_samples_per_s": (self.steps * self.cfg.batch_size / self._step_time_s)
            if self._step_time_s
            else None,
            "join_lag_ms": _pct(self._join_lag_ms),
            "policy_lag_ms": _pct(self._policy_lag_ms),
        }


def _keep(samples: list[float], value: float) -> None:
    # Bounded: the newest _LAG_SAMPLES values only.
    samples.append(value)
    if len(samples) > _LAG_SAMPLES:
        del samples[: len(samples) - _LAG_SAMPLES]


def _pct(samples: list[float]) -> dict[str, float | int] | None:
    if not samples:
        return None
    a = np.asarray(samples)
    return {
        "p50": float(np.percentile(a, 50)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "n": int(a.size),
    }
