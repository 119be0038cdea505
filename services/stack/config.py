"""Settings of `vlnav evaluate` (the evaluation the stack runs, embedded or against running services) and the
checks and choices the experiments' settings share (services/experiments/config.py). Each class is one
command's options (common/cli.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlnav.common import keys
from vlnav.common.config import opt
from vlnav.common.errors import UserError
from vlnav.common.task import PROFILES
from vlnav.common.vocab import EMBEDDING_KINDS, PROMPT_STYLES, normalize
from vlnav.services.encoder import EncoderConfig

DRIVERS = ("student", "expert")
EXPERT_POLICIES = ("pursuit", "ppo", "scripted")
EXPERT_ACTIONS = ("mean", "sampled")
DETERMINISTIC_ROWS = EncoderConfig.max_batch
"""Rows of every model call in the deterministic mode: the live encoder's max_batch, so a re-encoded row is the
same bits as the live one."""
"""pursuit | ppo: `vlnav expert serve`; scripted: the sim's scripted pursuit actor (fast start, tests)."""
EMBEDDED = ("auto", "always", "never")
PROFILE_NAMES = tuple(sorted(PROFILES))


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def check_ints(cfg: Any, low: int, *names: str) -> None:
    """ValueError naming the first of ``names`` that is not an int >= ``low``."""
    for name in names:
        value = getattr(cfg, name)
        if not _is_int(value) or value < low:
            kind = "a positive int" if low == 1 else f"an int >= {low}"
            raise ValueError(f"{name} must be {kind}, got {value!r}")


def check_seconds(cfg: Any, *names: str) -> None:
    for name in names:
        v = getattr(cfg, name)
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {' | '.join(choices)}, got {value!r}")


def check_model_name(model: str) -> None:
    """A UserError for a model name that can never load (an unknown tiny name, nothing at all); whether a hub
    id or directory is there is known only when it is resolved (``resolve_model``)."""
    from vlnav.services.encoder import TINY_NAMES, TINY_SPECS, is_tiny_name

    if not model:
        raise UserError("model must be named, got ''")
    if is_tiny_name(model) and model not in TINY_SPECS:
        raise UserError(f"unknown tiny model {model!r}; built-in tiny models: {', '.join(TINY_NAMES)}")


def resolve_model(model: str) -> None:
    """Make sure ``model`` loads before any process is started for it (a UserError says how to provide it)."""
    from vlnav.services.encoder import model_source

    try:
        model_source(model)
    except (ValueError, OSError) as exc:
        raise UserError(str(exc).splitlines()[0]) from None


def _prompt_style(cfg: Any) -> None:
    # Users type colour-only too; configs, reports and run names carry the one spelling.
    object.__setattr__(cfg, "prompt_style", normalize(cfg.prompt_style))
    check_choice("prompt_style", cfg.prompt_style, PROMPT_STYLES)


PROMPT_HELP = "Instruction style: spatial (the paper's) | color-only (colour-only accepted)."


@dataclass(frozen=True)
class EvalConfig:
    """Evaluate one policy on episodes 0..N-1 of a seed; starts sims and the actor itself when none run."""

    run: str = "default"
    """Run whose episode events are collected (and under which embedded services start)."""

    driver: str = field(default="student", metadata=opt(choices=DRIVERS))
    """Actor that drives the sim workers."""

    episodes: int = 100
    """Episodes 0..N-1 are evaluated; with the seed they fix start poses and targets."""

    seed: int = 1000
    """Evaluation seed (the same for every policy compared)."""

    profile: str | None = field(default=None, metadata=opt(choices=PROFILE_NAMES, aliases=("--task-profile",)))
    """Task profile (common.task.PROFILES; default: a student's checkpoint's, else paper)."""

    prompt_style: str | None = field(default=None, metadata=opt(help=PROMPT_HELP))
    """Instruction style of the sim workers (default: a student's checkpoint's, else spatial)."""

    checkpoint: Path | None = None
    """BC checkpoint of an embedded student (needed when driver=student starts one)."""

    model: str | None = None
    """Encoder of an embedded student (tiny-*, a hub id or a local directory; default: the checkpoint's, else
    tiny-siglip)."""

    embedding_kind: str | None = field(default=None, metadata=opt(choices=EMBEDDING_KINDS, aliases=("--kind",)))
    """Embedding an embedded encoder computes (default: the checkpoint's, else joint)."""

    expert_policy: str = field(default="ppo", metadata=opt(choices=EXPERT_POLICIES))
    """Embedded expert: ppo (the paper's, checkpoint in the repo) | pursuit (analytic) | scripted (the sim's
    scripted pursuit actor: starts in a second)."""

    expert_checkpoint: Path | None = None
    """PPO expert weights for expert_policy=ppo (none: the expert service's default)."""

    num_workers: int = field(default=2, metadata=opt(aliases=("--workers",)))
    """Embedded sim workers."""

    num_envs: int = field(default=4, metadata=opt(aliases=("--envs",)))
    """Envs per embedded sim worker."""

    max_episode_steps: int = 0
    """Step limit of an episode, replacing the profile's (paper 1000, reference 600); 0: the profile's. Ours,
    for quick runs: a shorter limit ends failing episodes as timeouts sooner, so the success rates it gives are
    not those of the profile."""

    timeout_s: float = 900.0
    """Give up when the episodes have not all ended after this long."""

    start_timeout_s: float = 180.0
    """How long embedded services may take to show their liveliness tokens."""

    embedded: str = field(default="auto", metadata=opt(choices=EMBEDDED))
    """auto: start services only when no sim worker of the run is alive; always; never."""

    json_out: Path | None = field(default=None, metadata=opt(flag="--json"))
    """Write the settings, the summary and every episode record here as JSON."""

    out: Path = Path("runs/evaluate")
    """Run directory of the services started here: their configs (configs/) and logs (logs/)."""

    deterministic: bool = True
    """Deterministic encoding (the encoder's --deterministic): every model call of one shape, so a run's
    embeddings, and so its students, repeat bit for bit; --no-deterministic: dynamic batching (throughput)."""

    record: Path | None = None
    """Record the run into this directory (MCAP files for Foxglove, docs/recording.md): a recorder starts
    before the embedded sim workers, which wait for it, and stops once it confirms every episode is written."""

    def __post_init__(self) -> None:
        keys.chunk(self.run, "run")
        check_choice("driver", self.driver, DRIVERS)
        check_ints(self, 1, "episodes", "num_workers", "num_envs")
        check_ints(self, 0, "seed", "max_episode_steps")
        if self.prompt_style is not None:
            _prompt_style(self)
        if self.driver == "expert" and self.model is not None:
            # Silently ignored, it would read as "the expert was evaluated with that encoder".
            raise UserError(
                f"--model {self.model}: the expert drives from the privileged state and uses no encoder; "
                "--model names an embedded student's (use it with --driver student)"
            )
        # What a student's checkpoint records fills the options left unset; one given must agree with it.
        from vlnav.services.learner import student_settings

        unset = {"model": "tiny-siglip", "embedding_kind": "joint", "profile": "paper", "prompt_style": "spatial"}
        flags = {
            "model": "--model",
            "embedding_kind": "--kind",
            "profile": "--profile",
            "prompt_style": "--prompt-style",
        }
        given = {name: getattr(self, name) for name in unset}
        settled = student_settings(given, self.checkpoint if self.driver == "student" else None, flags)
        for name, default in unset.items():
            if name == "model" and self.driver == "expert":
                continue  # the expert has no encoder: its evaluation names none
            object.__setattr__(self, name, default if settled[name] is None else settled[name])
        check_choice("profile", self.profile, PROFILE_NAMES)
        _prompt_style(self)
        check_choice("embedding_kind", self.embedding_kind, EMBEDDING_KINDS)
        check_choice("expert_policy", self.expert_policy, EXPERT_POLICIES)
        check_choice("embedded", self.embedded, EMBEDDED)
        check_seconds(self, "timeout_s", "start_timeout_s")
