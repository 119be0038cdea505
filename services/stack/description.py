"""The stack: every process an orchestrated run starts, described once, as the config of the command that
runs it (the config classes each service package defines: SimConfig, EncoderConfig, ServeConfig, ...).

A :class:`Service` pairs a name with such a config; the launcher writes the config to
``<run dir>/configs/<name>.json`` (``common.config.save_config``) and starts ``vlnav <command> --config <file>``
plus the bus options, so no command line is written by hand anywhere. Which command takes a config class is
read from the ``COMMANDS`` tuples the CLI registers (``command_of``).

The functions below are what `vlnav evaluate`, `vlnav pipeline`, `vlnav compare` and the expert's bus check
start; ``cluster`` is what compose.yaml runs (tests/cluster/test_compose_config.py checks the file against it).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from vlnav.common.cli import Command
from vlnav.services.registry import SERVICE_COMMAND_MODULES

SCRIPTED_EXPERT_ID = "scripted-expert"


@dataclass(frozen=True)
class Service:
    """One process of a stack: a `vlnav` command started from its config."""

    name: str
    """Unique label in its launcher: the stem of its log and config files."""
    config: Any
    """The settings of the command that runs it (an instance of that command's config class)."""
    kind: str | None = None
    """Liveliness kind the process declares once it is up (sim, encoder, expert, ...), waited on by the
    launcher; None for a job that runs to its end (reencode, train)."""
    log_level: str | None = None
    """--log-level of the child; None: its command's default."""

    @property
    def command(self) -> tuple[tuple[str, ...], Command]:
        return command_of(type(self.config))

    def argv(self, config_file: str | Path) -> list[str]:
        """`vlnav` arguments that start this service from ``config_file`` (bus options not included)."""
        path, _cmd = self.command
        level = ["--log-level", self.log_level] if self.log_level else []
        return [*path, "--config", str(config_file), *level]

    @property
    def joins_bus(self) -> bool:
        return self.command[1].bus


@functools.cache
def _commands() -> dict[type, list[tuple[tuple[str, ...], Command]]]:
    table: dict[type, list[tuple[tuple[str, ...], Command]]] = {}
    for module_name in SERVICE_COMMAND_MODULES:
        for cmd in getattr(importlib.import_module(module_name), "COMMANDS", ()):
            path = (cmd.group, cmd.name) if cmd.group else (cmd.name,)
            table.setdefault(cmd.config, []).append((path, cmd))
    return table


def command_of(cls: type) -> tuple[tuple[str, ...], Command]:
    """(command path, Command) of the one `vlnav` command whose config class is ``cls``."""
    found = _commands().get(cls, [])
    if len(found) != 1:
        names = ", ".join(" ".join(p) for p, _ in found) or "none"
        raise LookupError(
            f"{cls.__module__}.{cls.__qualname__} must be the config of exactly one vlnav command, found {names}"
        )
    return found[0]


def command_named(*path: str) -> Command:
    """The Command registered as `vlnav <path>`."""
    for entries in _commands().values():
        for p, cmd in entries:
            if p == path:
                return cmd
    raise LookupError(f"no vlnav command {' '.join(path)!r} declares a config")


def config_of_argv(
    argv: list[str], env: dict[str, str | None] | None = None, command: Command | None = None, prefix: int | None = None
) -> Any:
    """The config a `vlnav` command line resolves to, through that command's own options (its environment
    variables and --config files included), without running it. ``command`` (default: looked up by the
    first words of ``argv``) is the Command; ``prefix`` how many words name it."""
    import json
    import logging

    import typer
    from typer.testing import CliRunner

    from vlnav.common.cli import register
    from vlnav.common.config import build

    if command is None:
        for n in (2, 1):
            with contextlib.suppress(LookupError):
                command, prefix = command_named(*argv[:n]), n
                break
        else:
            raise LookupError(f"no vlnav command starts {' '.join(argv[:2])!r}")
    app = typer.Typer()
    register(app, dataclasses.replace(command, group=None))
    app.command("-")(lambda: None)  # two commands: typer then keeps the command's name on the line
    root = logging.getLogger()
    handlers, level = root.handlers[:], root.level
    try:  # the command sets up logging as a process would; the caller's logging stays as it was
        done = CliRunner().invoke(app, [command.name, *argv[prefix or 1 :], "--print-config"], env=env)
    finally:
        root.handlers[:] = handlers
        root.setLevel(level)
    if done.exit_code != 0:
        raise ValueError(f"vlnav {' '.join(argv)}: {done.output.strip()}")
    return build(command.config, json.loads(done.output))


# --- the services -----------------------------------------------------------------------------------------


def sim_workers(base: Any, prefix: str = "") -> list[Service]:
    """The ``base.num_workers`` workers of one SimConfig, worker i running episodes i, i+W, ..."""
    return [Service(f"{prefix}sim{i}", replace(base, worker_index=i), "sim") for i in range(base.num_workers)]


def sims(
    run: str,
    driver: str,
    episodes: int,
    seed: int,
    *,
    profile: str,
    num_workers: int,
    num_envs: int,
    evaluation: bool,
    prompt_style: str = "spatial",
    obs_mode: str = "pixels",
    prefix: str | None = None,
    wait_for: tuple[str, ...] = (),
    expert_mix: float = 0.0,
    max_episode_steps: int = 0,
) -> list[Service]:
    """Sim workers of a stage: seeded episodes 0..episodes-1 driven by ``driver``; ``wait_for``: services
    (kind or kind/id) that must be live before the first episode starts; ``expert_mix``: DAgger's beta;
    ``max_episode_steps``: the episodes' step limit (0: the profile's)."""
    from vlnav.services.sim import SimConfig

    overrides: tuple[tuple[str, Any], ...] = () if prompt_style == "spatial" else (("prompt_style", prompt_style),)
    if max_episode_steps:
        overrides += (("max_steps", max_episode_steps),)
    base = SimConfig(
        run=run,
        driver=driver,
        episodes=episodes,
        seed=seed,
        profile=profile,
        num_envs=num_envs,
        num_workers=num_workers,
        obs_mode=obs_mode,
        evaluation=evaluation,
        task_overrides=overrides,
        wait_for=wait_for,
        expert_mix=expert_mix,
    )
    return sim_workers(base, f"{run}-" if prefix is None else prefix)


def encoder(
    run: str, model: str, embedding_kind: str = "joint", ident: str = "enc0", name: str | None = None, **settings: Any
) -> Service:
    from vlnav.services.encoder import EncoderConfig

    cfg = EncoderConfig(run=run, model=model, ident=ident, embedding_kind=embedding_kind, **settings)
    return Service(name or f"{run}-encoder", cfg, "encoder")


def stage_encoder(run: str, base: Any) -> Service:
    """A stage's encoder: an orchestrator's encoder section (an EncoderConfig) under the stage's run."""
    return Service(f"{run}-encoder", replace(base, run=run, ident=base.ident or "enc0"), "encoder")


def expert(
    run: str, policy: str = "pursuit", checkpoint: Path | None = None, name: str | None = None, **settings: Any
) -> Service:
    """The expert actor; ``scripted`` is the sim's scripted pursuit actor (no torch: starts in a second)."""
    name = name or f"{run}-expert"
    if policy == "scripted":
        from vlnav.services.sim import ActorConfig

        return Service(name, ActorConfig(run=run, actor="expert", policy="pursuit", ident=SCRIPTED_EXPERT_ID), "expert")
    from vlnav.services.expert import ServeConfig

    # `expert serve` has no profile: a PPO checkpoint records the profile it was trained on.
    cfg = ServeConfig(run=run, policy=policy, checkpoint=Path(checkpoint) if checkpoint else None, **settings)
    return Service(name, cfg, "expert")


def student(run: str, checkpoint: str | Path, name: str | None = None, **settings: Any) -> Service:
    from vlnav.services.learner import StudentConfig

    return Service(name or f"{run}-student", StudentConfig(run=run, checkpoint=Path(checkpoint), **settings), "student")


def learner(run: str, name: str | None = None, **settings: Any) -> Service:
    """`vlnav learner serve`: the online learner of the run's (embedding, expert action) streams."""
    from vlnav.services.learner import LearnerConfig

    return Service(name or f"{run}-learner", LearnerConfig(run=run, **settings), "learner")


def recorder(run: str, out_dir: str | Path, name: str | None = None, **settings: Any) -> Service:
    """The recorder writes <out_dir>/<run>_NNN.mcap."""
    from vlnav.services.recorder import RecorderConfig

    return Service(name or f"{run}-recorder", RecorderConfig(run=run, out_dir=str(out_dir), **settings), "recorder")


def train(
    name: str,
    data: list[str],
    out: str | Path,
    epochs: int,
    model: str | None,
    profile: str,
    prompt_style: str | None,
    seed: int = 0,
    context: int = 1,
) -> Service:
    """`vlnav learner train`: BC from recordings to a checkpoint directory (``seed``: the BC seed; ``context``:
    embeddings per input row)."""
    from vlnav.services.learner import OfflineConfig

    return Service(
        name,
        OfflineConfig(
            data=tuple(Path(d) for d in data),
            out=Path(out),
            epochs=epochs,
            model=model,
            profile=profile,
            prompt_style=prompt_style,
            seed=seed,
            progress=False,
            context=context,
        ),
    )


# --- stacks -----------------------------------------------------------------------------------------------


def evaluation(cfg: Any) -> tuple[list[Service], list[Service]]:
    """What an embedded evaluation (services.stack.config.EvalConfig) starts: (actor and, for a student, its
    encoder, and with ``cfg.record`` the recorder; sim workers). The expert reads privileged state only, so its
    sims neither render nor encode. Recorded sims wait for the recorder: zenoh keeps no history, so a first
    batch published before the recorder subscribed would be missing from the recording."""
    if cfg.driver == "expert":
        actors = [expert(cfg.run, cfg.expert_policy, cfg.expert_checkpoint)]
    else:
        actors = [
            encoder(cfg.run, cfg.model, cfg.embedding_kind, deterministic=cfg.deterministic),
            student(cfg.run, cfg.checkpoint),
        ]
    record = getattr(cfg, "record", None)
    if record is not None:
        actors.append(recorder(cfg.run, record))
    workers = sims(
        cfg.run,
        cfg.driver,
        cfg.episodes,
        cfg.seed,
        profile=cfg.profile,
        num_workers=cfg.num_workers,
        num_envs=cfg.num_envs,
        evaluation=True,
        prompt_style=cfg.prompt_style,
        obs_mode="state" if cfg.driver == "expert" else "pixels",
        wait_for=("recorder",) if record is not None else (),
        max_episode_steps=cfg.max_episode_steps,
    )
    return actors, workers


def demonstrations(cfg: Any, run: str, prompt_style: str, mcap_dir: Path) -> tuple[list[Service], list[Service]]:
    """Expert demonstrations of a pipeline (services.stack.config.PipelineConfig): (encoder, expert, recorder;
    sim workers in pixels mode, so the recording holds images and embeddings)."""
    sampled = {"sample": True, "sample_seed": cfg.train_seed} if cfg.expert_actions == "sampled" else {}
    services = [
        stage_encoder(run, cfg.encoder),
        expert(run, cfg.expert_policy, cfg.expert_checkpoint, **sampled),
        recorder(run, mcap_dir),
    ]
    workers = sims(
        run,
        "expert",
        cfg.train_episodes,
        cfg.train_seed,
        profile=cfg.profile,
        num_workers=cfg.num_workers,
        num_envs=cfg.envs_for(cfg.train_episodes),
        evaluation=False,
        prompt_style=prompt_style,
        wait_for=("recorder",),
        max_episode_steps=cfg.max_episode_steps,
    )
    return services, workers


def dagger_iteration(
    cfg: Any,
    run: str,
    checkpoint: Path,
    mcap_dir: Path,
    beta: float,
    seed: int,
    online: dict[str, Any] | None = None,
) -> tuple[list[Service], list[Service]]:
    """One DAgger iteration of a pipeline: (encoder, expert labelling every batch, the student of the last
    iteration, recorder; sim workers driven by the student with the expert mixed in at ``beta``).

    ``online`` (online DAgger): the settings of a `vlnav learner serve` started from ``checkpoint`` (its
    buffer prefilled, its final policy saved: ``prefill``, ``out``, ...); the student follows it, and the sims
    wait for it, so it sees every pair of the iteration."""
    sampled: dict[str, Any] = {"sample": True, "sample_seed": seed} if cfg.expert_actions == "sampled" else {}
    services = [
        stage_encoder(run, cfg.encoder),
        expert(run, cfg.expert_policy, cfg.expert_checkpoint, **sampled),
    ]
    if online is not None:
        services.append(learner(run, init_checkpoint=Path(checkpoint), profile=cfg.profile, **online))
    services += [
        student(run, checkpoint, **({"follow": run} if online is not None else {})),
        recorder(run, mcap_dir),
    ]
    workers = sims(
        run,
        "student",
        cfg.dagger_episodes,
        seed,
        profile=cfg.profile,
        num_workers=cfg.num_workers,
        num_envs=cfg.envs_for(cfg.dagger_episodes),
        evaluation=False,
        wait_for=("recorder", "expert", *(("learner",) if online is not None else ())),
        expert_mix=beta,
        max_episode_steps=cfg.max_episode_steps,
    )
    return services, workers


def expert_check(cfg: Any, run: str) -> tuple[Service, Service]:
    """The expert's bus check (services.expert.config.EvalConfig): `vlnav expert serve` driving one
    state-mode sim worker on the same episodes the in-process check runs."""
    from vlnav.services.sim import SimConfig

    settings = {"sample": True, "sample_seed": cfg.seed} if cfg.sample else {}
    actor = expert(run, cfg.policy, cfg.checkpoint, name="expert", ident="eval", **settings)
    worker = SimConfig(
        run=run,
        driver="expert",
        obs_mode="state",
        profile=cfg.profile,
        episodes=cfg.episodes,
        seed=cfg.seed,
        num_envs=min(cfg.num_envs, cfg.episodes),
        evaluation=cfg.spawn == "eval",
    )
    return actor, Service("sim", worker, "sim")


# --- the cluster (compose.yaml) ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ClusterSettings:
    """compose.yaml's settings; each field is the environment variable VLNAV_<NAME> (same defaults)."""

    run: str = "cluster"
    model: str = "tiny-siglip"
    sims: int = 2
    """Sim workers of the demonstrations (scale `sim` to this)."""
    eval_sims: int = 1
    """Sim workers of the student's evaluation (scale `eval-sim` to this)."""
    envs: int = 4
    train_episodes: int = 24
    eval_episodes: int = 20
    train_seed: int = 0
    eval_seed: int = 1000
    epochs: int = 30
    profile: str = "paper"
    expert_policy: str = "pursuit"
    sim_task: str = "prompt_style=spatial"
    """One --task override of every sim worker."""
    stage_timeout_s: float = 3600.0

    @classmethod
    def from_env(cls, env: dict[str, str]) -> ClusterSettings:
        from vlnav.common.config import build

        return build(
            cls,
            {
                # Every field has a str, int or float default (never MISSING), whose type parses its variable.
                f.name: type(f.default)(env[f"VLNAV_{f.name.upper()}"])  # type: ignore[misc]
                for f in dataclasses.fields(cls)
                if f"VLNAV_{f.name.upper()}" in env
            },
        )


NOT_VLNAV_COMMANDS = ("init", "watchdog", "report")
"""compose services that run something else than a `vlnav` command (their own entrypoint)."""
NOT_DESCRIBED = ("router",)
"""compose services of a `vlnav` command outside the service packages (services/commands.py, which the
stack may not import: tests/foundation/test_boundaries.py); tests/cluster/test_compose_config.py checks them."""


def cluster(s: ClusterSettings = ClusterSettings(), replica: int = 0, boot: str = "0") -> dict[str, Service]:
    """compose.yaml's `vlnav` services, one replica's view ({replica} and {boot} as the entry point fills them)."""
    from vlnav.services.encoder import EncoderConfig
    from vlnav.services.sim import SimConfig, parse_overrides
    from vlnav.services.stack.config import EvalConfig

    runs = f"/data/runs/{s.run}"
    task = parse_overrides([s.sim_task])

    def sim(worker_id: str, **kw: Any) -> SimConfig:
        return SimConfig(run=s.run, profile=s.profile, num_envs=s.envs, task_overrides=task, worker_id=worker_id, **kw)

    def stage_sim(worker_id: str, driver: str, episodes: int, seed: int, workers: int, **kw: Any) -> SimConfig:
        """A replica's worker of a stage, starting once that stage's evaluator listens."""
        return sim(
            worker_id,
            driver=driver,
            episodes=episodes,
            seed=seed,
            worker_index=replica,
            num_workers=workers,
            wait_for=(f"evaluator/{driver}",),
            **kw,
        )

    def collector(driver: str, episodes: int, seed: int, json_name: str) -> EvalConfig:
        return EvalConfig(
            run=s.run,
            driver=driver,
            embedded="never",
            episodes=episodes,
            seed=seed,
            profile=s.profile,
            timeout_s=s.stage_timeout_s,
            json_out=Path(f"{runs}/{json_name}"),
        )

    services = [
        encoder(s.run, s.model, ident=f"enc{replica}", name="encoder", device="cpu"),
        Service(
            "encoder-gpu",
            EncoderConfig(run=s.run, model=s.model, ident=f"gpu{replica}", device="cuda", dtype="float16"),
            "encoder",
        ),
        expert(s.run, s.expert_policy, name="expert", ident=f"expert{replica}"),
        # restart: on-failure brings a crashed recorder back: --resume continues in its folder.
        recorder(s.run, f"{runs}/demos", name="recorder", resume=True),
        Service("sim", stage_sim(f"sim{replica}-{boot}", "expert", s.train_episodes, s.train_seed, s.sims), "sim"),
        Service("collect", collector("expert", s.train_episodes, s.train_seed, "collect.json")),
        # The prompt style is the recording's (VLNAV_SIM_TASK may make it color-only): read from the data.
        train("train", [f"{runs}/demos"], f"{runs}/bc", s.epochs, None, s.profile, None),
        student(s.run, f"{runs}/bc", name="student", ident=f"student{replica}"),
        Service(
            "eval-sim",
            stage_sim(f"eval{replica}-{boot}", "student", s.eval_episodes, s.eval_seed, s.eval_sims, evaluation=True),
            "sim",
        ),
        Service(
            "expert-sim",
            sim(
                f"xeval0-{boot}",
                driver="expert",
                evaluation=True,
                obs_mode="state",
                episodes=s.eval_episodes,
                seed=s.eval_seed,
                wait_for=("evaluator/expert",),
            ),
            "sim",
        ),
        Service("evaluate-student", collector("student", s.eval_episodes, s.eval_seed, "eval_student.json")),
        Service("evaluate-expert", collector("expert", s.eval_episodes, s.eval_seed, "eval_expert.json")),
    ]
    return {svc.name: svc for svc in services}
