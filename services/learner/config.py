"""Settings of the learner's commands; each class is its command's CLI (common/cli.py derives the options):
`vlnav learner train` (:class:`OfflineConfig`, whose hyper-parameters :class:`BCTrainConfig` are what
``train_bc`` takes), `vlnav learner serve` (:class:`LearnerConfig`) and `vlnav student` (:class:`StudentConfig`).

Offline and online training share the network, optimiser and task settings (:class:`PolicyTraining`), and
every command its torch settings (:class:`TorchSettings`). Nothing here imports torch at import time, so
`vlnav --help` stays fast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from vlnav.common import keys
from vlnav.common.config import opt, paths_in
from vlnav.common.task import PROFILES
from vlnav.common.vocab import EMBEDDING_KINDS, OUTCOMES, PROMPT_STYLES, normalize

DEFAULT_HIDDEN_SIZES: tuple[int, ...] = (256, 256)
"""The authors' network: two hidden layers of 256."""

LR_SCHEDULES = ("cosine", "exponential", "constant")


def _positive_int(name: str, value: object, allow_zero: bool = False) -> None:
    low = 0 if allow_zero else 1
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def _non_negative_number(name: str, value: object) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


def _paths(text: str) -> tuple[Path, ...]:
    """``"demos/,dagger/iter1/"`` -> (Path("demos"), Path("dagger/iter1"))."""
    return tuple(Path(p.strip()) for p in text.split(",") if p.strip())


def parse_hidden(text: str) -> tuple[int, ...]:
    """``"256,256"`` -> (256, 256); ``""`` -> () (a linear policy)."""
    try:
        return tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"expected comma-separated ints like 256,256, got {text!r}") from None


@dataclass(frozen=True)
class TorchSettings:
    """Where and on how many threads torch runs."""

    device: str = "cpu"
    """Torch device: cpu, cuda, cuda:1, ..."""
    torch_threads: int = field(default=1, metadata=opt(flag="--threads"))
    """Torch CPU threads (0: torch's default, all cores). One by default: the learner shares the host with the
    pipeline, and on a busy host two contended intra-op threads made this small MLP 15x slower than one."""

    def __post_init__(self) -> None:
        _positive_int("torch_threads", self.torch_threads, allow_zero=True)
        import torch  # here, not at module level: building a config is rare, `vlnav --help` is not

        try:
            torch.device(self.device)
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"device is not a torch device: {self.device!r} ({exc})") from None

    def apply_threads(self) -> None:
        """Set torch's CPU thread count (the command's, not ``train_bc``'s, job: a benchmark sets its own)."""
        if self.torch_threads:
            import torch

            torch.set_num_threads(self.torch_threads)


@dataclass(frozen=True)
class PolicyTraining(TorchSettings):
    """Network, optimiser and task settings that offline and online behaviour cloning share."""

    hidden_sizes: tuple[int, ...] = field(
        default=DEFAULT_HIDDEN_SIZES, metadata=opt(flag="--hidden", parse=parse_hidden, cli_type=str)
    )
    """Width of each hidden ReLU layer of the MLP, input to output, comma separated (default 256,256, the
    paper's; empty: a linear policy)."""
    lr: float = 1e-3
    """Initial Adam learning rate."""
    lr_final_fraction: float = 0.1
    """The learning rate decays to (offline: at the last step) and never below this fraction of ``lr``."""
    batch_size: int = 256
    """Samples per optimiser step."""
    seed: int = 0
    """Seed of weight initialisation and batch order (offline also of the episode split)."""
    standardize: bool = True
    """Standardise inputs with a per-dimension mean and std of the training data (online: refitted at each
    publication, the first layer compensated)."""
    profile: str = field(default="paper", metadata=opt(aliases=("--task-profile",), choices=tuple(sorted(PROFILES))))
    """Task profile of the demonstrations (common.task.PROFILES), recorded in the checkpoint."""
    prompt_style: str = "spatial"
    """Prompt style of the demonstrations' instructions: spatial | color-only (colour-only too), recorded in
    the checkpoint."""

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        if any(isinstance(h, bool) or not isinstance(h, int) or h < 1 for h in self.hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive ints, got {self.hidden_sizes!r}")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive finite number, got {self.lr!r}")
        if not (isinstance(self.lr_final_fraction, (int, float)) and 0 < self.lr_final_fraction <= 1):
            raise ValueError(f"lr_final_fraction must be in (0, 1], got {self.lr_final_fraction!r}")
        _positive_int("batch_size", self.batch_size)
        _positive_int("seed", self.seed, allow_zero=True)
        # None (offline training only): the data tells (services/learner/facts.py).
        if self.profile is not None and self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {sorted(PROFILES)}, got {self.profile!r}")
        if self.prompt_style is not None:
            object.__setattr__(self, "prompt_style", normalize(self.prompt_style))
        if self.prompt_style is not None and self.prompt_style not in PROMPT_STYLES:
            raise ValueError(f"prompt_style must be one of {list(PROMPT_STYLES)}, got {self.prompt_style!r}")


@dataclass(frozen=True)
class BCTrainConfig(PolicyTraining):
    """Hyper-parameters of one offline behaviour-cloning run (what ``train_bc`` takes)."""

    lr_schedule: str = field(default="cosine", metadata=opt(choices=LR_SCHEDULES))
    """How the learning rate decays per step: cosine, exponential or constant."""
    epochs: int = 30
    """Passes over the training split."""
    val_fraction: float = 0.1
    """Fraction of episodes (not frames) held out for validation; 0 disables validation."""
    weight_decay: float = 0.0
    """Adam L2 weight decay."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got {self.lr_schedule!r}")
        _positive_int("epochs", self.epochs)
        if not (isinstance(self.val_fraction, (int, float)) and 0 <= self.val_fraction < 1):
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if not (isinstance(self.weight_decay, (int, float)) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")


@dataclass(frozen=True, kw_only=True)
class OfflineConfig(BCTrainConfig):
    """`vlnav learner train`: behaviour cloning from recordings or arrays, written as a checkpoint."""

    data: tuple[Path, ...]
    """MCAP recordings or .npz files, or directories of them (repeatable)."""
    out: Path
    """Checkpoint directory to write (replaced atomically)."""
    actor: str = "expert"
    """Actor whose recorded actions are the targets (MCAP)."""
    outcomes: tuple[str, ...] = field(default=(), metadata=opt(flag="--outcome"))
    """Keep only episodes that ended so (repeatable, MCAP), e.g. success."""
    model: str | None = field(default=None, metadata=opt(aliases=("--encoder-model",)))
    """Encoder model id, when the data does not name it."""
    embedding_kind: str | None = field(default=None, metadata=opt(aliases=("--kind",), choices=EMBEDDING_KINDS))
    """Embedding kind, when the data does not name it (then joint)."""
    progress: bool = True
    """Show progress (a bar on a terminal, plain lines otherwise)."""
    context: int = 1
    """Embeddings per input row: the current one and the K - 1 before it in the episode (a student with
    memory, services/learner/context.py); 1: the current one only, the paper's student."""
    profile: str | None = field(  # type: ignore[assignment]  # None: from the data
        default=None, metadata=opt(aliases=("--task-profile",), choices=tuple(sorted(PROFILES)))
    )
    """Task profile of the demonstrations, recorded in the checkpoint (default: the one the recordings show,
    paper when they show none); naming another than the data's is refused."""
    prompt_style: str | None = None  # type: ignore[assignment]
    """Prompt style of the demonstrations: spatial | color-only (colour-only too), recorded in the checkpoint
    (default: the one the recordings' instructions show, spatial when they show none); naming another than the
    data's is refused."""
    tensorboard: Path | None = None
    """Also log the training curves (loss per step and epoch, validation loss, learning rate) to TensorBoard
    event files in this directory (needs the `tensorboard` package: pip install vlnav[tensorboard])."""

    def __post_init__(self) -> None:
        super().__post_init__()
        paths_in(self, "data", "data must name at least one recording, .npz file or directory")
        if self.tensorboard is not None:
            object.__setattr__(self, "tensorboard", Path(self.tensorboard))
        keys.chunk(self.actor, "actor name")
        if isinstance(self.context, bool) or not isinstance(self.context, int) or not 1 <= self.context <= 64:
            raise ValueError(f"context must be an int in [1, 64], got {self.context!r}")
        bad = sorted(set(self.outcomes) - set(OUTCOMES))
        if bad:
            raise ValueError(f"unknown outcomes {bad}; known: {list(OUTCOMES)}")
        if self.embedding_kind is not None and self.embedding_kind not in EMBEDDING_KINDS:
            raise ValueError(f"embedding_kind must be one of {EMBEDDING_KINDS}, got {self.embedding_kind!r}")


@dataclass(frozen=True)
class JoinConfig:
    """How the stream joiner pairs embedding batches with expert action batches."""

    max_pending: int = 4096
    """Batches waiting for their other half; beyond it the oldest is dropped and counted as missing."""
    max_pending_bytes: int = 256 * 1024 * 1024
    """Array bytes the waiting halves may hold (64 envs x 1152 floats is 295 kB a batch); beyond it the
    oldest is dropped and counted as missing."""
    pending_timeout_s: float = 30.0
    """A half that waited this long for its partner is dropped and counted as missing (0: never)."""
    remember_joined: int = 65536
    """(worker, seq) pairs remembered after joining, so late duplicates are recognised and ignored."""

    def __post_init__(self) -> None:
        _positive_int("max_pending", self.max_pending)
        _positive_int("max_pending_bytes", self.max_pending_bytes)
        _non_negative_number("pending_timeout_s", self.pending_timeout_s)
        _positive_int("remember_joined", self.remember_joined)


DEFAULT_MIN_SAMPLES = 512


@dataclass(frozen=True)
class LearnerConfig(PolicyTraining):
    """`vlnav learner serve`: the online behaviour-cloning learner; joins the bus streams, trains, publishes
    policy updates."""

    run: str = "default"
    """Run whose embeddings and expert actions are learned from; policy updates go to the same run."""
    expert_actor: str = field(default="expert", metadata=opt(flag="--expert"))
    """Actor whose action batches are the targets."""
    ident: str = field(default="learner-0", metadata=opt(flag="--id"))
    """Service id on the bus."""
    lr_half_life_steps: int = 20000
    """The learning rate halves every this many optimiser steps (down to lr_final_fraction)."""
    buffer_rows: int = 200_000
    """Most training samples kept; the oldest are overwritten first (a ring buffer)."""
    val_rows: int = 20_000
    """Most validation samples kept (ring buffer of held-out episodes)."""
    val_every_n_episodes: int = 10
    """Episodes whose index is a multiple of this go to validation, never to training (0: no validation)."""
    min_samples: int | None = None
    """Training starts once the buffer holds this many samples (default 512, or buffer_rows when smaller)."""
    steps_per_sample: float = 4.0
    """Training budget in sample-uses per received sample: at most
    ``steps_per_sample * received / batch_size`` optimiser steps (0: train as fast as possible)."""
    publish_every_steps: int = field(default=500, metadata=opt(flag="--publish-every"))
    """Publish a policy update after every this many optimiser steps (and always at the end)."""
    max_steps: int = 0
    """Stop after this many optimiser steps (0: until stopped)."""
    idle_exit_s: float = 0.0
    """Stop when no new sample has arrived for this long, counted from the first sample (0: never)."""
    out: Path | None = None
    """Also save the final policy as a checkpoint directory here."""
    init_checkpoint: Path | None = None
    """Start from this checkpoint's policy (weights, standardiser, architecture, encoder and task facts)
    instead of random weights; the stream must fit it (online DAgger: the previous iteration's student)."""
    prefill: tuple[Path, ...] = field(default=(), metadata=opt(parse=lambda text: _paths(text), cli_type=str))
    """MCAP recordings or .npz files, or directories of them (comma separated), whose (embedding, expert action)
    rows fill the buffer before the learner joins the bus (online DAgger: every label so far). Rows from
    here count toward the training budget only without --init-checkpoint (a policy started from a checkpoint
    has learnt them already)."""
    inbox_size: int = 1024
    """Bounded subscriber queues: a full queue slows the must-arrive publishers instead of losing data."""
    join: JoinConfig = field(default_factory=JoinConfig, metadata=opt(cli=False))
    """Stream join settings (in a --config file: an object of JoinConfig fields)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        keys.chunk(self.run, "run name")
        keys.chunk(self.expert_actor, "expert actor name")
        keys.chunk(self.ident, "learner id")
        if isinstance(self.join, dict):  # from a --config file
            object.__setattr__(self, "join", JoinConfig(**self.join))
        for name in ("lr_half_life_steps", "buffer_rows", "val_rows", "publish_every_steps", "inbox_size"):
            _positive_int(name, getattr(self, name))
        for name in ("val_every_n_episodes", "max_steps"):
            _positive_int(name, getattr(self, name), allow_zero=True)
        if self.val_every_n_episodes == 1:
            raise ValueError("val_every_n_episodes = 1 would send every episode to validation; use 0 or >= 2")
        _non_negative_number("steps_per_sample", self.steps_per_sample)
        _non_negative_number("idle_exit_s", self.idle_exit_s)
        if self.min_samples is None:
            object.__setattr__(self, "min_samples", min(DEFAULT_MIN_SAMPLES, self.buffer_rows))
        _positive_int("min_samples", self.min_samples)
        if self.min_samples > self.buffer_rows:  # type: ignore[operator]  # an int by now
            raise ValueError(f"min_samples ({self.min_samples}) exceeds buffer_rows ({self.buffer_rows})")
        if self.out is not None:
            object.__setattr__(self, "out", Path(self.out))
        if self.init_checkpoint is not None:
            object.__setattr__(self, "init_checkpoint", Path(self.init_checkpoint))
        object.__setattr__(self, "prefill", tuple(Path(p) for p in self.prefill))


@dataclass(frozen=True)
class StudentConfig(TorchSettings):
    """`vlnav student`: the student actor, answering every embedding batch with the BC policy's actions."""

    run: str = "default"
    """Run whose embedding batches are answered (actions go to keys.act(run, actor, worker))."""
    checkpoint: Path | None = None
    """Checkpoint directory to act with; with --follow it is the policy used until the first update."""
    follow: str | None = None
    """Run whose policy updates (keys.policy(follow)) are swapped in between steps."""
    actor: str = "student"
    """Actor name in the action keys and ActBatch.actor."""
    ident: str = field(default="student-0", metadata=opt(flag="--id"))
    """Service id on the bus."""
    first_policy_timeout_s: float = 0.0
    """With --follow and no checkpoint: give up when no policy arrived in this long (0: wait forever)."""
    latest_query_timeout_s: float = 2.0
    """How long to ask the learner for its latest policy at start (a late joiner's catch-up)."""
    inbox_size: int = 256
    """Bounded embedding queue; when full the oldest batch is dropped (and counted), never the stream slowed."""

    def __post_init__(self) -> None:
        super().__post_init__()
        keys.chunk(self.run, "run name")
        keys.chunk(self.actor, "actor name")
        keys.chunk(self.ident, "student id")
        if self.follow is not None:
            keys.chunk(self.follow, "followed run name")
        if self.checkpoint is None and self.follow is None:
            raise ValueError("the student needs a checkpoint, a run to follow, or both (got neither)")
        if self.checkpoint is not None:
            object.__setattr__(self, "checkpoint", Path(self.checkpoint))
        _non_negative_number("first_policy_timeout_s", self.first_policy_timeout_s)
        _non_negative_number("latest_query_timeout_s", self.latest_query_timeout_s)
        _positive_int("inbox_size", self.inbox_size)
