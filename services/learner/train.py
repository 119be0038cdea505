"""Offline behaviour-cloning training: fit a BCPolicy to (embedding, expert action) pairs with MSE.

Validation is split by episode, never by frame: neighbouring frames of one episode are near-duplicates,
so a frame-level split would measure memorisation instead of generalisation to unseen episodes. The
weights with the lowest validation loss are the ones returned.
"""

from __future__ import annotations

import copy
import csv
import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from vlnav.common import fingerprint
from vlnav.common.errors import UserError
from vlnav.common.fixed_calls import deterministic_torch
from vlnav.common.progress import track
from vlnav.services.learner.config import BCTrainConfig, OfflineConfig
from vlnav.services.learner.model import ACTION_DIM, BCPolicy

logger = logging.getLogger(__name__)

LOSS_CSV = "bc_loss.csv"
LOSS_PNG = "bc_loss.png"

# Rows per forward pass when evaluating the validation loss (bounded memory, no autograd).
_EVAL_CHUNK_ROWS = 8192


class TrainInputError(UserError):
    """Training arrays that cannot be trained on (empty, misshapen, not finite)."""


@dataclass(frozen=True)
class TrainResult:
    """What ``train_bc`` returns: the best-validation model and how training went."""

    model: BCPolicy
    """The policy with the weights of ``best_epoch``, in eval mode."""
    history: list[dict[str, Any]]
    """One dict per epoch: epoch (1-based), train_loss, val_loss (None without validation), lr (at epoch start)."""
    best_epoch: int
    """Epoch whose weights were kept (lowest val_loss; the last epoch without validation)."""
    n_train: int
    """Training samples."""
    n_val: int
    """Validation samples."""
    train_episodes: tuple[int, ...]
    """Episode ids in the training split, sorted."""
    val_episodes: tuple[int, ...]
    """Episode ids in the validation split, sorted (disjoint from ``train_episodes``)."""
    samples_per_s: float
    """Training throughput: samples through forward, backward and optimiser step per second of wall time."""
    train_time_s: float = 0.0
    """Wall time of the whole run, validation included."""
    data_sha256: str = ""
    """Fingerprint of the training arrays (embeddings, actions, episode ids) in the order given: equal for two
    runs on the same demonstrations (common.fingerprint)."""
    config: BCTrainConfig = field(default_factory=BCTrainConfig)
    """The configuration used."""

    @property
    def best_val_loss(self) -> float | None:
        return self.history[self.best_epoch - 1]["val_loss"]

    def data_summary(self) -> dict[str, Any]:
        """JSON-ready summary of data and outcome, meant for a checkpoint's ``training_data``."""
        best = self.history[self.best_epoch - 1]
        return {
            "n_train": self.n_train,
            "n_val": self.n_val,
            "n_train_episodes": len(self.train_episodes),
            "n_val_episodes": len(self.val_episodes),
            "epochs": len(self.history),
            "best_epoch": self.best_epoch,
            "train_loss": best["train_loss"],
            "val_loss": best["val_loss"],
            "samples_per_s": self.samples_per_s,
            "data_sha256": self.data_sha256,
            "gradient_steps": sum(-(-self.n_train // self.config.batch_size) for _ in self.history),
            "config": {
                "hidden_sizes": list(self.config.hidden_sizes),
                "lr": self.config.lr,
                "lr_schedule": self.config.lr_schedule,
                "lr_final_fraction": self.config.lr_final_fraction,
                "batch_size": self.config.batch_size,
                "val_fraction": self.config.val_fraction,
                "seed": self.config.seed,
                "standardize": self.config.standardize,
                "weight_decay": self.config.weight_decay,
            },
        }


def train_bc(
    X: np.ndarray,
    Y: np.ndarray,
    episode_ids: np.ndarray,
    cfg: BCTrainConfig,
    out_dir: Path | None = None,
    progress: bool = True,
    tensorboard: Path | None = None,
    context: int = 1,
) -> TrainResult:
    """Train a BCPolicy on embeddings ``X`` [M, D] (or ``context`` embeddings side by side, [M, K * D]:
    services/learner/context.py) and expert actions ``Y`` [M, 2].

    ``episode_ids`` [M] (integers, unique per episode across the whole data set, e.g. across workers)
    decides the validation split. With ``out_dir`` the loss curves are written there as ``bc_loss.csv``
    and ``bc_loss.png``; with ``tensorboard`` they are also logged as TensorBoard scalars in that directory
    (``bc/train_loss``, ``bc/val_loss``, ``bc/lr`` per epoch, ``bc/batch_loss`` per step).

    Raises:
        TrainInputError: empty input, wrong dimensions or dtypes, mismatched lengths, NaN/inf in X or Y.
    """
    X, Y, episode_ids = _validate_inputs(X, Y, episode_ids)
    t_start = time.perf_counter()
    train_rows, val_rows, train_eps, val_eps = split_by_episode(episode_ids, cfg.val_fraction, cfg.seed)
    logger.info(
        "BC: %d train samples (%d episodes), %d validation samples (%d episodes), dim %d",
        train_rows.size,
        len(train_eps),
        val_rows.size,
        len(val_eps),
        X.shape[1],
    )

    device = torch.device(cfg.device)
    deterministic_torch(str(device))  # a GPU's kernels too: a seed's student repeats bit for bit
    # A private RNG stream: the caller's global torch RNG state is left as it was.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model = BCPolicy(
            X.shape[1] // context, cfg.hidden_sizes, Y.shape[1], standardize=cfg.standardize, context=context
        )
    if cfg.standardize:
        model.fit_standardizer(X, train_rows)
    model.to(device)

    X_t = torch.from_numpy(X)
    Y_t = torch.from_numpy(Y)
    steps_per_epoch = math.ceil(train_rows.size / cfg.batch_size)
    total_steps = steps_per_epoch * cfg.epochs
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _lr_factor(cfg, total_steps))
    loss_fn = nn.MSELoss()
    batch_gen = torch.Generator().manual_seed(cfg.seed)
    train_idx = torch.from_numpy(train_rows)

    history: list[dict[str, Any]] = []
    best_state: dict[str, torch.Tensor] | None = None
    best_val = math.inf
    best_epoch = cfg.epochs
    step_time_s = 0.0

    board = track("bc training", total=total_steps, unit="steps", enabled=progress)
    with board as bar, _tensorboard(tensorboard) as tb:
        for epoch in range(1, cfg.epochs + 1):
            lr_now = optimizer.param_groups[0]["lr"]
            model.train()
            perm = train_idx[torch.randperm(train_idx.numel(), generator=batch_gen)]
            loss_sum = 0.0
            t_epoch = time.perf_counter()
            for start in range(0, perm.numel(), cfg.batch_size):
                rows = perm[start : start + cfg.batch_size]
                xb = X_t[rows].to(device, non_blocking=True)
                yb = Y_t[rows].to(device, non_blocking=True)
                loss = loss_fn(model(xb), yb)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                scheduler.step()
                # .item() synchronises with the device, so the timing below is honest on a GPU too.
                loss_value = loss.item()
                loss_sum += loss_value * rows.numel()
                bar.advance(1, epoch=epoch, loss=loss_value)
                if tb is not None:
                    tb.add_scalar("bc/batch_loss", loss_value, bar.done)
            step_time_s += time.perf_counter() - t_epoch
            train_loss = loss_sum / train_rows.size

            val_loss = _mean_loss(model, X_t, Y_t, val_rows, device) if val_rows.size else None
            history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val_loss, "lr": lr_now})
            if tb is not None:
                tb.add_scalar("bc/train_loss", train_loss, epoch)
                tb.add_scalar("bc/lr", lr_now, epoch)
                if val_loss is not None:
                    tb.add_scalar("bc/val_loss", val_loss, epoch)
            logger.debug("epoch %d: train %.5f val %s lr %.2e", epoch, train_loss, val_loss, lr_now)
            if val_loss is not None and val_loss < best_val:
                best_val = val_loss
                best_epoch = epoch
                best_state = copy.deepcopy(model.state_dict())

    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    samples_per_s = train_rows.size * cfg.epochs / step_time_s if step_time_s > 0 else float("inf")
    result = TrainResult(
        model=model,
        history=history,
        best_epoch=best_epoch,
        n_train=int(train_rows.size),
        n_val=int(val_rows.size),
        train_episodes=train_eps,
        val_episodes=val_eps,
        samples_per_s=samples_per_s,
        train_time_s=time.perf_counter() - t_start,
        config=cfg,
        data_sha256=fingerprint.of_arrays(X, Y, episode_ids),
    )
    logger.info(
        "BC done: best epoch %d (val %s, train %.5f), %.0f samples/s",
        best_epoch,
        result.best_val_loss,
        history[best_epoch - 1]["train_loss"],
        samples_per_s,
    )
    if out_dir is not None:
        write_loss_curves(history, Path(out_dir))
    return result


def run_offline(cfg: OfflineConfig) -> TrainResult:
    """`vlnav learner train`: read the data, train, and save the checkpoint with its loss curves in it.

    Raises:
        UserError: the destination cannot be replaced (checked before training), the data cannot be read or
            does not name its encoder, or it contradicts ``model`` / ``embedding_kind``.
    """
    import tempfile

    from vlnav.common import __version__
    from vlnav.services.learner import data as data_mod
    from vlnav.services.learner.checkpoint import check_destination, save_checkpoint

    cfg.apply_threads()
    check_destination(cfg.out)
    if cfg.tensorboard is not None:
        require_tensorboard()
    task = data_task(cfg)  # before the (slower) join: an option that contradicts the data fails at once
    ds = data_mod.load(list(cfg.data), actor=cfg.actor, outcomes=list(cfg.outcomes) or None)
    model = _named_once("--model", "encoded by", cfg.model, ds.model)
    if not model:
        raise UserError("the data does not name its encoder: pass --model")
    embedding_kind = _named_once("--embedding-kind", "of kind", cfg.embedding_kind, ds.embedding_kind) or "joint"
    from vlnav.services.learner.context import stack

    with tempfile.TemporaryDirectory() as curves:
        result = train_bc(
            stack(ds.emb, ds.episodes, cfg.context),
            ds.actions,
            ds.episodes,
            cfg,
            out_dir=Path(curves),
            progress=cfg.progress,
            tensorboard=cfg.tensorboard,
            context=cfg.context,
        )
        extra_files = {f.name: f.read_bytes() for f in Path(curves).iterdir()}
    stats = {"recording_stats": ds.stats["recording_stats"]} if "recording_stats" in ds.stats else {}
    meta = {
        "model": model,
        "embedding_kind": embedding_kind,
        "profile": task["profile"],
        "prompt_style": task["prompt_style"],
        "instruction_update": task["instruction_update"],
        "vlnav_version": __version__,
        "policy_version": 0,
        "training_data": {
            **result.data_summary(),
            "files": ds.files,
            "actor": cfg.actor,
            "outcomes": list(cfg.outcomes) or None,
            "task_facts": task["sources"],
            **stats,
        },
    }
    save_checkpoint(cfg.out, result.model, meta, extra_files=extra_files)
    return result


def data_task(cfg: OfflineConfig) -> dict[str, Any]:
    """Task profile, prompt style and instruction rule for the checkpoint: what the data shows, which an option
    given must match (a UserError naming both); where the data shows nothing, the option, else the default.
    ``sources`` says which of the three each came from."""
    from vlnav.common.task import get_profile
    from vlnav.services.learner import data as data_mod
    from vlnav.services.learner import facts as facts_mod

    shown = facts_mod.task_facts(data_mod.expand(list(cfg.data)))
    out: dict[str, Any] = {"sources": {"evidence": shown.evidence or None}}
    for name, flag, given, default in (
        ("profile", "--profile", cfg.profile, "paper"),
        ("prompt_style", "--prompt-style", cfg.prompt_style, "spatial"),
    ):
        recorded = getattr(shown, name)
        out[name] = facts_mod.settled(flag, given, name, recorded, "the data", default=default)
        out["sources"][name] = "data" if recorded is not None else ("option" if given is not None else "default")
        if recorded is None:
            logger.info(
                "the data does not show its %s: %s %r", facts_mod.FACT_LABELS[name], out["sources"][name], out[name]
            )
    update = shown.instruction_update
    out["instruction_update"] = update if update is not None else get_profile(out["profile"]).instruction_update
    out["sources"]["instruction_update"] = "data" if update is not None else "profile"
    return out


def _named_once(flag: str, verb: str, given: str | None, in_data: str | None) -> str | None:
    """What the user named, else what the data names; a UserError when both name something different."""
    if given and in_data and given != in_data:
        raise UserError(f"{flag} {given!r} but the data was {verb} {in_data!r}")
    return given or in_data


def split_by_episode(
    episode_ids: np.ndarray, val_fraction: float, seed: int
) -> tuple[np.ndarray, np.ndarray, tuple[int, ...], tuple[int, ...]]:
    """Rows and episode ids of the train and validation splits: whole episodes go to one side.

    The validation side gets ``round(val_fraction * n_episodes)`` episodes, at least one when
    ``val_fraction > 0`` and at least one episode is left for training. Deterministic given ``seed``.
    """
    episodes = np.unique(episode_ids)
    n_val = 0
    if val_fraction > 0:
        if episodes.size < 2:
            logger.warning(
                "only %d episode in the data: no validation split is possible (val_loss will be None, "
                "the last epoch's weights are kept)",
                episodes.size,
            )
        else:
            n_val = min(max(1, round(val_fraction * episodes.size)), episodes.size - 1)
    shuffled = np.random.default_rng(seed).permutation(episodes)
    val_eps = np.sort(shuffled[:n_val])
    is_val = np.isin(episode_ids, val_eps)
    val_rows = np.flatnonzero(is_val)
    train_rows = np.flatnonzero(~is_val)
    train_eps = np.sort(shuffled[n_val:])
    return train_rows, val_rows, tuple(int(e) for e in train_eps), tuple(int(e) for e in val_eps)


def write_loss_curves(history: list[dict[str, Any]], out_dir: Path) -> tuple[Path, Path]:
    """Write ``bc_loss.csv`` and ``bc_loss.png`` (train and validation MSE per epoch, log y)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / LOSS_CSV
    with csv_path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["epoch", "train_loss", "val_loss", "lr"])
        for row in history:
            val = "" if row["val_loss"] is None else f"{row['val_loss']:.8g}"
            writer.writerow([row["epoch"], f"{row['train_loss']:.8g}", val, f"{row['lr']:.8g}"])

    # The object API with an Agg canvas: no pyplot global state, no display needed.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    epochs = [row["epoch"] for row in history]
    ax.plot(epochs, [row["train_loss"] for row in history], marker=".", label="train")
    val_points = [(row["epoch"], row["val_loss"]) for row in history if row["val_loss"] is not None]
    if val_points:
        ax.plot(*zip(*val_points, strict=True), marker=".", label="validation")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE")
    ax.set_title("behaviour cloning loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    png_path = out_dir / LOSS_PNG
    fig.savefig(png_path)
    return csv_path, png_path


# --- helpers -------------------------------------------------------------------------------------


def _validate_inputs(
    X: np.ndarray, Y: np.ndarray, episode_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    for name, arr in (("X", X), ("Y", Y), ("episode_ids", episode_ids)):
        if not isinstance(arr, np.ndarray):
            raise TrainInputError(f"{name} must be a numpy array, got {type(arr).__name__}")
    if X.ndim != 2:
        raise TrainInputError(f"X must be 2-D [M, D], got shape {X.shape}")
    if Y.ndim != 2 or Y.shape[1] != ACTION_DIM:
        raise TrainInputError(f"Y must have shape [M, {ACTION_DIM}], got {Y.shape}")
    if episode_ids.ndim != 1:
        raise TrainInputError(f"episode_ids must be 1-D [M], got shape {episode_ids.shape}")
    if not (X.shape[0] == Y.shape[0] == episode_ids.shape[0]):
        raise TrainInputError(
            f"lengths differ: X has {X.shape[0]} rows, Y {Y.shape[0]}, episode_ids {episode_ids.shape[0]}"
        )
    if X.shape[0] == 0:
        raise TrainInputError("no samples: X, Y and episode_ids are empty")
    if X.shape[1] == 0:
        raise TrainInputError(f"X has zero columns (shape {X.shape})")
    for name, arr in (("X", X), ("Y", Y)):
        if not np.issubdtype(arr.dtype, np.floating):
            raise TrainInputError(f"{name} must be a floating array (float32), got dtype {arr.dtype}")
    if not np.issubdtype(episode_ids.dtype, np.integer):
        raise TrainInputError(f"episode_ids must be integers, got dtype {episode_ids.dtype}")
    X = np.ascontiguousarray(X, dtype=np.float32)
    Y = np.ascontiguousarray(Y, dtype=np.float32)
    for name, arr in (("X", X), ("Y", Y)):
        bad_row = _first_non_finite_row(arr)
        if bad_row is not None:
            raise TrainInputError(f"{name} contains NaN or inf (first in row {bad_row})")
    n_outside = int(np.count_nonzero(np.abs(Y) > 1.0))
    if n_outside:
        logger.warning(
            "%d action values lie outside [-1, 1], which the tanh output cannot reach; clip them upstream",
            n_outside,
        )
    return X, Y, episode_ids.astype(np.int64, copy=False)


def _first_non_finite_row(arr: np.ndarray) -> int | None:
    # Chunked so that checking 150k x 1152 floats does not allocate a full boolean copy.
    for start in range(0, arr.shape[0], _EVAL_CHUNK_ROWS):
        ok = np.isfinite(arr[start : start + _EVAL_CHUNK_ROWS]).all(axis=1)
        if not ok.all():
            return start + int(np.argmin(ok))
    return None


def _lr_factor(cfg: BCTrainConfig, total_steps: int) -> Callable[[int], float]:
    final = cfg.lr_final_fraction
    span = max(total_steps - 1, 1)

    def factor(step: int) -> float:
        # LambdaLR calls this with the number of steps taken; the last optimiser step sees span.
        t = min(step / span, 1.0)
        if cfg.lr_schedule == "cosine":
            return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * t))
        if cfg.lr_schedule == "exponential":
            return final**t
        return 1.0

    return factor


def _mean_loss(model: BCPolicy, X_t: torch.Tensor, Y_t: torch.Tensor, rows: np.ndarray, device: torch.device) -> float:
    model.eval()
    total = 0.0
    with torch.inference_mode():
        for start in range(0, rows.size, _EVAL_CHUNK_ROWS):
            idx = torch.from_numpy(rows[start : start + _EVAL_CHUNK_ROWS])
            pred = model(X_t[idx].to(device))
            total += torch.sum((pred - Y_t[idx].to(device)) ** 2).item()
    return total / (rows.size * Y_t.shape[1])


@contextmanager
def _tensorboard(log_dir: Path | None) -> Iterator[Any]:
    """A TensorBoard SummaryWriter on ``log_dir``, or None; a UserError when the package is missing."""
    if log_dir is None:
        yield None
        return
    writer = open_tensorboard(log_dir)
    try:
        yield writer
    finally:
        writer.close()


def require_tensorboard() -> Any:
    """torch's SummaryWriter class; a UserError when the `tensorboard` package (an optional extra) is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise UserError(
            f"--tensorboard needs the tensorboard package ({exc}): pip install 'vlnav[tensorboard]'"
        ) from None
    return SummaryWriter


def open_tensorboard(log_dir: Path) -> Any:
    """A SummaryWriter writing TensorBoard event files into ``log_dir`` (created)."""
    writer_cls = require_tensorboard()
    Path(log_dir).mkdir(parents=True, exist_ok=True)
    return writer_cls(log_dir=str(log_dir))
