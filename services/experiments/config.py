"""Settings of the experiments: `vlnav pipeline` (and `vlnav dagger`), `vlnav compare`, `vlnav probe spatial`
and `vlnav reencode`. Each class is one command's options (common/cli.py)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar

from vlnav.common.config import opt
from vlnav.common.errors import UserError
from vlnav.common.vocab import EMBEDDING_KINDS
from vlnav.services.encoder import EncoderConfig
from vlnav.services.stack.config import (
    EXPERT_ACTIONS,
    EXPERT_POLICIES,
    PROFILE_NAMES,
    EvalConfig,
    check_choice,
    check_ints,
    check_model_name,
    check_seconds,
)

RECORD_EVALUATIONS = ("first-seed", "all", "none")

PIPELINE_PRESETS: dict[str, dict[str, Any]] = {
    "none": {},
    # The authors recorded 156,672 sampled-action transitions (about 1,400 episodes; reference-code.md) and
    # evaluated 100 episodes per policy; five BC seeds are our choice, to see the spread between students.
    "paper-scale": {
        "train_episodes": 1400,
        "expert_actions": "sampled",
        "eval_episodes": 100,
        "bc_seeds": 5,
        "timeout_s": 6 * 3600.0,
    },
}
"""`vlnav pipeline --preset`: field values applied below --config and the options given."""

ENCODER_OPTIONS = ("model", "deterministic")
"""The encoder section's fields that `vlnav pipeline` takes as options (--encoder.model, --encoder.deterministic;
their old spellings --model and --deterministic too): the rest is the service's (batching, device) or set per
stage (run, id, embedding kind)."""

MAX_AUTO_ENVS = 16
"""Most envs per worker chosen automatically (one batch of 16 256x256 images is 3 MB)."""


def step_limit(cfg: EvalConfig | PipelineConfig) -> dict[str, str]:
    """The ledger's input for --max-episode-steps: none at 0, so the stages of runs made before the option
    existed stay reusable."""
    return {"max_episode_steps": str(cfg.max_episode_steps)} if cfg.max_episode_steps else {}


def ledger_settings(cfg: PipelineConfig, *names: str) -> dict[str, str]:
    """The settings ``names`` of a run as text, for the ledger's inputs, under the names they had before the
    encoder section (``model``, ``deterministic``: ``PipelineConfig.MOVED``), so the stages of runs made
    earlier stay reusable."""
    out = {}
    for name in names:
        holder, field_name = cfg, name
        if name in cfg.MOVED:
            section, field_name = cfg.MOVED[name].split(".", 1)
            holder = getattr(cfg, section)
        out[name] = str(getattr(holder, field_name))
    return out


DAGGER_SEED_STEP = 100
"""DAgger iteration i runs its episodes with seed train_seed + DAGGER_SEED_STEP * i: new start poses."""


@dataclass(frozen=True)
class PipelineConfig:
    """The whole experiment on this machine: demonstrations (MCAP), BC, evaluation of student and expert on the
    same seeds, controls, report. Every service runs as its own process on a peer mesh of this command's own
    (no router); each stage's bus run is named after --out, so there is no --run."""

    PRESETS: ClassVar[dict[str, dict[str, Any]]] = PIPELINE_PRESETS

    out: Path = Path("runs/pipeline")
    """Run directory: recordings, checkpoints, every service's config and log, the report."""

    ENCODER: ClassVar[EncoderConfig] = EncoderConfig(model="sim-siglip", deterministic=True)
    """The encoder section's default: `sim-siglip` (the SigLIP architecture vlnav pretrained on this arena, kept
    in the repository; sim-siglip-1 is its first recipe), deterministic. Code changes it with
    ``dataclasses.replace(PipelineConfig.ENCODER, model=...)``."""

    MOVED: ClassVar[dict[str, str]] = {"model": "encoder.model", "deterministic": "encoder.deterministic"}
    """Fields of runs made before the encoder section (their pipeline-config.json still loads)."""

    encoder: EncoderConfig = field(
        default_factory=lambda: PipelineConfig.ENCODER,
        metadata=opt(fields=ENCODER_OPTIONS, old_flags={"model": ("--model",), "deterministic": ("--deterministic",)}),
    )
    """The encoder of every stage that collects (each its own process under the stage's run; the embedded
    evaluations' encoders and the re-encoded controls get its model and determinism): --encoder.model (--model)
    is sim-siglip by default, tiny-siglip (random weights: fast tests), or a hub id / local dir, e.g.
    google/siglip-so400m-patch14-384."""

    profile: str = field(default="paper", metadata=opt(choices=PROFILE_NAMES, aliases=("--task-profile",)))
    """Task profile."""

    train_episodes: int = 40
    """Expert demonstrations recorded for BC."""

    eval_episodes: int = 30
    """Evaluation episodes per policy (the same seeds for student and expert)."""

    train_seed: int = 0
    """Seed of the demonstration episodes."""

    eval_seed: int = 2000
    """Seed of the evaluation episodes: unseen start poses, distinct from every training seed (the
    demonstrations' --train-seed, the shipped PPO experts' 1000, the BC seeds 0..N-1)."""

    bc_seeds: int = 3
    """Students trained per setting on the same demonstrations, with BC seeds 0..N-1 (weight initialisation,
    batch order, held-out episodes); the report gives each seed's success, the mean and the spread."""

    preset: str = field(default="none", metadata=opt(choices=tuple(PIPELINE_PRESETS)))
    """Defaults for a whole experiment, below --config and the options given: none | paper-scale (the
    authors' data size with sampled expert actions, 100 evaluation episodes, 5 BC seeds; docs/evaluation.md
    gives its time)."""

    expert_policy: str = field(default="ppo", metadata=opt(choices=EXPERT_POLICIES))
    """Expert giving the demonstrations: ppo (the paper's, checkpoint in the repo) | pursuit | scripted."""

    expert_checkpoint: Path | None = None
    """PPO expert weights (expert_policy=ppo; none: the repository's)."""

    expert_actions: str = field(default="mean", metadata=opt(choices=EXPERT_ACTIONS))
    """The PPO expert's demonstration actions: mean (the action the robot executes on average; vlnav's
    default) or sampled (drawn from its Gaussian, as the authors recorded them; each row's draw is seeded by
    (train seed, episode, step), so a run repeats)."""

    num_workers: int = field(default=2, metadata=opt(aliases=("--workers",)))
    """Sim workers."""

    num_envs: int = field(default=0, metadata=opt(aliases=("--envs",)))
    """Envs per sim worker; 0: enough for every episode of a stage to run at once (at most 16), which keeps
    batches full: a step's cost is mostly latency when few envs are active."""

    max_episode_steps: int = 0
    """Step limit of every episode of the run (demonstrations, DAgger, evaluations), replacing the profile's
    (paper 1000, reference 600); 0: the profile's. Ours, for quick runs (the test suite's pipelines use 250):
    a shorter limit ends failing episodes as timeouts sooner, so its success rates are not the profile's; the
    report's settings state the limit used."""

    epochs: int = 30
    """BC training epochs."""

    controls: bool = True
    """Also train and evaluate the controls: text-only and image-only embeddings, color-only prompts."""

    context: int = 1
    """K > 1 also trains and evaluates a student with memory: the paper's setting with the last K embeddings of
    the episode side by side as its input (services/learner/context.py; ours, not the paper's); 1: none. With
    --dagger-iterations, a second DAgger chain starts from it (DAgger with memory, offline only)."""

    dagger_iterations: int = 0
    """DAgger iterations after BC for the paper's setting (Ross, Gordon and Bagnell 2011; ours, not the
    paper's): in iteration i the student of iteration i-1 drives --dagger-episodes new episodes with the
    expert's action mixed in at beta = --dagger-beta ** i, the expert labels every step, and BC retrains on
    every label so far (docs/learner.md). 0: BC only."""

    dagger_episodes: int = 20
    """Episodes of each DAgger iteration (seed --train-seed + 100 i)."""

    dagger_beta: float = 0.5
    """p of DAgger's schedule beta_i = p ** i: the probability that a step of iteration i applies the expert's
    action instead of the student's."""

    dagger_online: bool = field(default=False, metadata=opt(aliases=("--online",)))
    """Online DAgger: during each iteration `vlnav learner serve` (started from the previous iteration's
    student, its buffer filled with every label so far) learns from every (embedding, expert action) pair of
    the iteration as it streams, the student driving hot-swaps its updates, and the learner's last policy is
    the iteration's student. NOT bit-for-bit repeatable (swaps land at timing-dependent steps); default:
    BC retrained offline after each iteration, which repeats."""

    dagger_publish_every: int = field(default=20, metadata=opt(flag="--publish-every"))
    """Online DAgger: optimiser steps between two of the learner's policy updates (its training budget is
    --epochs uses of each streamed sample)."""

    timeout_s: float = 1800.0
    """Per-stage limit for collecting or evaluating."""

    record_evaluations: str = field(default="first-seed", metadata=opt(choices=RECORD_EVALUATIONS))
    """Record evaluation runs into <out>/eval-recordings/<stage>/ (MCAP: the student's actions, paths and
    images for Foxglove, the report's trajectory figure): first-seed (the expert and BC seed 0 of each setting),
    all, none."""

    videos: int = 0
    """MP4 videos of the first K evaluation episodes of each setting (BC seed 0) beside the report, from the
    evaluations' recordings (ego view beside the top view, the instruction as a caption); needs the video extra."""

    tensorboard: bool = False
    """Also write the run as TensorBoard event files into <out>/tensorboard/ once the report is written: BC
    losses per student, evaluation success and outcome counts per policy, the settings as hparams with the
    headline success rates, the report's figures (needs the tensorboard extra; docs/evaluation.md)."""

    parallel: int = 3
    """Jobs run at once: the BC trainings of a setting's seeds, and the student evaluations (each its own stack
    of sims, encoder and student). Results do not depend on it: the deterministic mode makes every episode
    independent of timing."""

    demos: Path | None = None
    """Reuse this recording of expert demonstrations (an MCAP file or a folder of them, e.g. another run's
    demos/) instead of collecting the spatial ones; its embeddings must come from --model."""

    resume: bool = False
    """Reuse the stages of an earlier run in --out whose inputs are unchanged and whose outputs still match
    their fingerprints (<out>/stages.json); redo the others and what depends on them."""

    overwrite: bool = False
    """Replace an earlier run in --out (without it, or --resume, a directory holding a run is refused)."""

    def __post_init__(self) -> None:
        if self.resume and self.overwrite:
            raise ValueError("choose one of resume and overwrite")
        check_choice("record_evaluations", self.record_evaluations, RECORD_EVALUATIONS)
        if self.demos is not None:
            demos = Path(self.demos)
            if not (demos.is_file() or (demos.is_dir() and any(demos.glob("*.mcap")))):
                raise ValueError(f"demos must be an MCAP file or a folder of them, got {str(demos)!r}")
        check_ints(self, 0, "num_envs", "train_seed", "eval_seed", "videos", "dagger_iterations", "max_episode_steps")
        check_ints(self, 1, "dagger_episodes", "dagger_publish_every")
        if not 1 <= self.context <= 64:
            raise ValueError(f"context must be an int in [1, 64], got {self.context!r}")
        if not (isinstance(self.dagger_beta, (int, float)) and 0.0 <= self.dagger_beta <= 1.0):
            raise ValueError(f"dagger_beta must be a probability in [0, 1], got {self.dagger_beta!r}")
        if self.dagger_iterations and self.demos is not None:
            raise ValueError(
                "dagger_iterations needs demonstrations collected by this run (it counts their labels and "
                "collects BC at DAgger's episodes from the same seed): leave out demos"
            )
        if self.dagger_iterations and self.dagger_online and self.context > 1:
            raise ValueError(
                "dagger_online with context > 1: the online learner trains students without memory; DAgger with "
                "memory (a chain from the student with memory) runs offline: leave out --dagger-online"
            )
        dagger_seeds = [self.train_seed + DAGGER_SEED_STEP * i for i in range(1, self.dagger_iterations + 1)]
        if self.eval_seed in dagger_seeds:
            raise ValueError(
                f"eval_seed {self.eval_seed} is the seed of a DAgger iteration (train_seed + {DAGGER_SEED_STEP} i): "
                "choose another, so that evaluation episodes are unseen"
            )
        check_ints(self, 1, "train_episodes", "eval_episodes", "num_workers", "epochs", "bc_seeds", "parallel")
        if self.train_seed == self.eval_seed:
            raise ValueError(f"eval_seed must differ from train_seed (unseen episodes), got {self.eval_seed!r}")
        if self.eval_seed < self.bc_seeds:
            raise ValueError(
                f"eval_seed must differ from every BC seed (0..{self.bc_seeds - 1}), got {self.eval_seed!r}"
            )
        check_choice("preset", self.preset, tuple(PIPELINE_PRESETS))
        check_choice("profile", self.profile, PROFILE_NAMES)
        check_choice("expert_policy", self.expert_policy, EXPERT_POLICIES)
        check_choice("expert_actions", self.expert_actions, EXPERT_ACTIONS)
        if self.expert_actions == "sampled" and self.expert_policy != "ppo":
            raise ValueError(
                f"expert_actions=sampled needs expert_policy=ppo (pursuit is deterministic), "
                f"got expert_policy={self.expert_policy!r}"
            )
        if not str(self.out):
            raise ValueError("out must name a run directory, got ''")
        check_model_name(self.encoder.model)
        fixed = replace(self.encoder, **{name: getattr(self.ENCODER, name) for name in ENCODER_OPTIONS})
        if fixed != self.ENCODER:
            # The evaluations' encoders and the re-encoded controls use the service's defaults for these: a
            # changed max_batch, say, would give the live and the re-encoded rows different bits.
            changed = [f.name for f in fields(EncoderConfig) if getattr(fixed, f.name) != getattr(self.ENCODER, f.name)]
            raise UserError(
                f"encoder.{', encoder.'.join(changed)}: a pipeline sets only encoder.model and "
                "encoder.deterministic (every stage's encoder keeps the rest at the service's defaults)"
            )
        check_seconds(self, "timeout_s")

    def envs_for(self, episodes: int) -> int:
        """Envs per worker for a stage of ``episodes`` episodes."""
        if self.num_envs:
            return self.num_envs
        return max(1, min(MAX_AUTO_ENVS, -(-episodes // self.num_workers)))


def _models(text: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in text.split(",") if m.strip())


@dataclass(frozen=True)
class DaggerConfig(PipelineConfig):
    """`vlnav dagger`: the paper's setting by BC, then DAgger iterations on the bus, the expert beside them; the
    pipeline with --dagger-iterations 2 --no-controls by default (docs/evaluation.md, "DAgger")."""

    out: Path = Path("runs/dagger")
    """Run directory."""

    controls: bool = False
    """Also train and evaluate the controls (text-only, image-only, colour-only)."""

    dagger_iterations: int = 2
    """DAgger iterations after BC (at least 1): in iteration i the student of iteration i-1 drives
    --dagger-episodes new episodes with the expert's action mixed in at beta = --dagger-beta ** i, the expert
    labels every step, and BC retrains on every label so far."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.dagger_iterations < 1:
            raise ValueError(f"dagger_iterations must be >= 1 for vlnav dagger, got {self.dagger_iterations!r}")


@dataclass(frozen=True)
class CompareConfig(PipelineConfig):
    """One set of demonstrations re-encoded per model, one BC per model, the same evaluation seeds; table + chart."""

    out: Path = Path("runs/compare")
    """Run directory."""

    encoder: EncoderConfig = field(
        default_factory=lambda: PipelineConfig.ENCODER,
        metadata=opt(fields=("deterministic",), old_flags={"deterministic": ("--deterministic",)}),
    )
    """Each model's encoder; its model is the first of ``models`` (it encodes the demonstrations collected
    here)."""

    controls: bool = field(default=False, metadata=opt(cli=False))
    """No controls in a comparison."""

    context: int = field(default=1, metadata=opt(cli=False))
    dagger_iterations: int = field(default=0, metadata=opt(cli=False))
    dagger_episodes: int = field(default=20, metadata=opt(cli=False))
    dagger_beta: float = field(default=0.5, metadata=opt(cli=False))
    dagger_online: bool = field(default=False, metadata=opt(cli=False))
    dagger_publish_every: int = field(default=20, metadata=opt(cli=False))
    """A comparison of encoders is BC only."""

    models: tuple[str, ...] = field(
        default=("tiny-siglip", "tiny-clip", "tiny-vilt"), metadata=opt(parse=_models, cli_type=str)
    )
    """Comma-separated encoders, e.g. tiny-siglip,tiny-clip,tiny-vilt."""

    def __post_init__(self) -> None:
        if not self.models:
            raise UserError("--models needs at least one model")
        if len(set(self.models)) != len(self.models):
            raise UserError(f"--models lists a model twice: {', '.join(self.models)}")
        for m in self.models:
            check_model_name(m)
        object.__setattr__(self, "encoder", replace(self.encoder, model=self.models[0]))
        super().__post_init__()


@dataclass(frozen=True)
class ProbeConfig:
    """The paper's Table 1: cosine distances of joint embeddings, same versus different 3x3 grid cell."""

    model: str = "tiny-siglip"
    """Encoder (tiny-siglip, tiny-clip, tiny-vilt or a hub id)."""

    configs: int = 300
    """Reference images (each with a same- and a different-cell partner); at least 2. At 300 the kept
    sim-siglip's 95 % intervals exclude 0 in both settings; at the former 45 they spanned about +-30 points."""

    seed: int = 0
    """Seed of the sphere colours and placements."""

    profile: str = field(default="paper", metadata=opt(choices=PROFILE_NAMES, aliases=("--task-profile",)))
    """Task profile whose camera, sphere size and colours the probe scene uses."""

    out: Path = Path("runs/probe")
    """Output folder."""

    def __post_init__(self) -> None:
        check_model_name(self.model)
        check_ints(self, 2, "configs")
        check_ints(self, 0, "seed")
        check_choice("profile", self.profile, PROFILE_NAMES)


@dataclass(frozen=True)
class ReencodeConfig:
    """Write the same demonstrations with embeddings of another model (one set of demos, several encoders)."""

    files: tuple[str, ...] = field(metadata=opt(positional=True))
    """Recorded MCAP files (or folders of them) with images (pixels mode), read in order."""

    model: str
    """Encoder model for the new embeddings: tiny-siglip | tiny-clip | tiny-vilt | a directory | a cached hub id."""

    out: str
    """Output MCAP file; refused if it exists."""

    embedding_kind: str = field(default="joint", metadata=opt(choices=EMBEDDING_KINDS, aliases=("--kind",)))
    """What the new embeddings are made of."""

    device: str = "auto"
    """cpu | cuda | cuda:N | auto."""

    dtype: str = "auto"
    """float32 | float16 | bfloat16 | auto."""

    batch_rows: int = 64
    """Images per model call (several observation batches are encoded together)."""

    images: str = field(default="none", metadata=opt(choices=("raw", "png", "none")))
    """Camera channels in the output (the images stay in the raw observation batches either way)."""
    deterministic: bool = True
    """Every model call of 32 rows (padded), so each row's embedding is the same bits as in the pipeline's
    live encoder; --no-deterministic encodes each observation batch as one call."""

    def __post_init__(self) -> None:
        from vlnav.services.recorder import IMAGE_MODES

        if not self.files:
            raise UserError("reencode needs at least one input file")
        check_model_name(self.model)
        check_choice("embedding_kind", self.embedding_kind, EMBEDDING_KINDS)
        check_ints(self, 1, "batch_rows")
        check_choice("images", self.images, IMAGE_MODES)
        if Path(self.out).exists():
            raise UserError(f"{self.out} exists; reencode never overwrites")
