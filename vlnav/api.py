"""The in-process Python API: what a researcher scripts, without the bus or any child process.

    import vlnav

    env = vlnav.make_env(profile="paper", obs_mode="pixels")          # gymnasium env (vlnav/Nav-v0)
    encoder = vlnav.load_encoder("sim-siglip", embedding_kind="joint")          # a frozen VLM, as the encoder service runs it
    emb = encoder.encode(images, instructions)                        # [N, dim] float32
    policy = vlnav.load_policy("runs/pipeline/bc-joint-spatial/seed0")
    actions = policy.act(emb)                                         # [N, 2] wheel commands in [-1, 1]
    result = vlnav.evaluate("runs/pipeline/bc-joint-spatial/seed0", episodes=30)
    rows = vlnav.read_recording("runs/pipeline/demos")                # embeddings, actions, episodes, ...

Every function builds on the code the services run (SimWorker's stepping, the encoder's model calls, the
student's memory and fixed-shape policy calls), so an in-process evaluation gives the same episodes, bit for
bit, as `vlnav evaluate` on the same checkpoint, seed and CPU (tests/foundation/test_api.py compares them).
Heavy imports (torch, transformers, mujoco) happen inside the calls, never at ``import vlnav``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["Evaluation", "Policy", "evaluate", "load_encoder", "load_policy", "make_env", "read_recording"]


def make_env(profile: str = "paper", obs_mode: str = "pixels", **kwargs: Any) -> Any:
    """A gymnasium env of the task (``gymnasium.make("vlnav/Nav-v0", ...)``): ``obs_mode`` pixels (the robot's
    camera image and the instruction) or state (the privileged state the expert reads); ``kwargs`` go to
    vlnav.common.gym_env.NavEnv (``seed``, ``first_episode``, ``episode_stride``, ``render_mode``,
    ``task_overrides``)."""
    import gymnasium as gym

    from vlnav.common.gym_env import ENV_ID, register_envs

    register_envs()
    return gym.make(ENV_ID, profile=profile, obs_mode=obs_mode, **kwargs)


def load_encoder(
    model: str = "sim-siglip", embedding_kind: str = "joint", *, device: str = "cpu", deterministic: bool = True
) -> Any:
    """The frozen encoder the encoder service would run: ``model`` a built-in name (sim-siglip, tiny-siglip,
    so400m-random-L1, ...), a hub id or a local directory; ``embedding_kind`` joint, image or text. Its ``encode(images,
    instructions)`` takes uint8 images [N, H, W, 3] and N strings and returns [N, dim] float32.
    ``deterministic``: every model call of one shape (the service's default), so a row's embedding does not
    depend on the rows beside it."""
    from vlnav.services.encoder import EncoderConfig, open_encoder

    return open_encoder(
        EncoderConfig(model=model, embedding_kind=embedding_kind, device=device, deterministic=deterministic)
    )


@dataclass
class Policy:
    """A BC checkpoint ready to act: ``act(embeddings)`` gives the wheel commands; ``meta`` is the checkpoint's
    config (encoder model, embedding kind, profile, prompt style, training data, ...)."""

    model: Any
    """The vlnav.services.learner.BCPolicy (a torch module)."""
    meta: dict[str, Any]
    path: Path

    @property
    def context(self) -> int:
        """Embeddings per input row: 1, or K for a memory student (rows are K embeddings, newest first)."""
        return int(self.model.context)

    def act(self, embeddings: Any) -> Any:
        """[N, 2] float actions of N input rows, in the student service's fixed-shape calls."""
        from vlnav.services.learner import POLICY_CALL_ROWS

        return self.model.act(embeddings, call_rows=POLICY_CALL_ROWS)


def load_policy(path: str | Path) -> Policy:
    """The BC checkpoint directory ``path`` (model.safetensors + config.json), checked as the student checks it.

    Raises:
        vlnav.services.learner.CheckpointError: ``path`` is not a readable checkpoint.
    """
    from vlnav.services.learner import load_checkpoint

    model, meta = load_checkpoint(Path(path))
    return Policy(model, meta, Path(path))


@dataclass
class Evaluation:
    """Episodes 0..N-1 of one seed, driven by one policy in this process."""

    records: list[dict[str, Any]]
    """One per episode, sorted: the evaluator's episode record (outcome, steps, return, path length, ...)."""
    settings: dict[str, Any] = field(default_factory=dict)
    """What was evaluated: checkpoint, encoder model, embedding kind, profile, prompt style, seed, episodes."""

    @property
    def successes(self) -> int:
        from vlnav.common.vocab import Outcome

        return sum(r["outcome"] == Outcome.SUCCESS for r in self.records)

    @property
    def success_rate(self) -> float:
        return self.successes / len(self.records) if self.records else 0.0


def evaluate(
    checkpoint: str | Path,
    *,
    episodes: int = 30,
    seed: int | None = None,
    num_envs: int = 8,
    profile: str | None = None,
    prompt_style: str | None = None,
    model: str | None = None,
    embedding_kind: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Evaluation:
    """Evaluate the student of ``checkpoint`` on episodes 0..episodes-1 of ``seed`` in this process: the same
    settings as `vlnav evaluate --driver student --checkpoint ...` (model, embedding kind, profile and prompt style
    from the checkpoint unless given, and then they must agree; the evaluation seed by default), the same
    episodes and the same records. ``progress(done, total)`` is called after each episode ends.

    Raises:
        vlnav.common.errors.UserError: a setting that contradicts the checkpoint, an unknown model, a missing
            checkpoint.
    """
    from dataclasses import replace

    from vlnav.common.errors import UserError
    from vlnav.services.encoder import open_encoder
    from vlnav.services.learner import Memory
    from vlnav.services.sim import SimWorker
    from vlnav.services.stack import description
    from vlnav.services.stack.config import EvalConfig

    if not Path(checkpoint).exists():
        raise UserError(f"student checkpoint not found: {str(checkpoint)!r}")
    given = {
        "seed": seed,
        "profile": profile,
        "prompt_style": prompt_style,
        "model": model,
        "embedding_kind": embedding_kind,
    }
    settled = {name: value for name, value in given.items() if value is not None}
    cfg = EvalConfig(checkpoint=Path(checkpoint), episodes=episodes, num_workers=1, num_envs=num_envs, **settled)
    actors, workers = description.evaluation(cfg)
    (enc_cfg,) = [svc.config for svc in actors if svc.kind == "encoder"]
    policy = load_policy(checkpoint)
    encoder = open_encoder(enc_cfg)
    memory = Memory(policy.context)
    records: dict[int, dict[str, Any]] = {}
    for svc in workers:
        # The wait for peers is a bus matter: in one process there is nobody to wait for.
        worker = SimWorker(replace(svc.config, wait_for=()))
        try:
            _drive(worker, encoder, policy, memory, cfg, records, progress)
        finally:
            worker.close()
    settings = {
        "checkpoint": str(checkpoint),
        "model": cfg.model,
        "embedding_kind": cfg.embedding_kind,
        "profile": cfg.profile,
        "prompt_style": cfg.prompt_style,
        "seed": cfg.seed,
        "episodes": cfg.episodes,
        "encoder batching": encoder.batching,
    }
    return Evaluation([records[e] for e in sorted(records)], settings)


def _drive(
    worker: Any,
    encoder: Any,
    policy: Policy,
    memory: Any,
    cfg: Any,
    records: dict[int, dict[str, Any]],
    progress: Callable[[int, int], None] | None,
) -> None:
    """Step ``worker``'s episodes to their ends, each batch encoded and answered as the services would."""
    events = worker.start()
    while not worker.finished:
        for group in range(len(worker.groups)):
            pending = worker.next_batch(group)
            if pending is None:
                continue
            obs = pending.batch
            images = None if obs.images is None else [encoder.prepare_images(obs.images)]
            emb = encoder.encode(images, list(obs.instructions))
            rows = memory.rows(obs.worker, obs.env_ids, obs.episodes, obs.episode_steps, emb)
            pending.actions = policy.act(rows).astype("float64")
            events.extend(worker.apply(pending))
        for ev in events:
            if ev.event == "end" and ev.driver == cfg.driver and 0 <= ev.episode < cfg.episodes:
                records[ev.episode] = ev.to_record()
                if progress is not None:
                    progress(len(records), cfg.episodes)
        events = []


def read_recording(
    paths: str | Path | Iterable[str | Path], actor: str = "expert", outcomes: Iterable[str] | None = None
) -> Any:
    """Every joined (observation, embedding, action) row of MCAP recordings (files or directories), in the
    canonical order offline BC trains in: ``.emb``, ``.actions``, ``.episodes``, ``.episode_steps``,
    ``.env_ids``, ``.model``, ``.embedding_kind`` (vlnav.common.dataset.Demonstrations). ``actor``: whose
    actions (expert or student); ``outcomes``: keep only episodes that ended so (e.g. ``["success"]``).

    Raises:
        vlnav.common.dataset.RecordingError: a missing, empty or corrupt recording.
    """
    from vlnav.common import dataset

    return dataset.load(paths, actor=actor, outcomes=outcomes)
