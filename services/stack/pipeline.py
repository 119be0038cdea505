"""`vlnav pipeline`: the whole experiment on one machine, every service its own process on a peer mesh.

Stages: start encoder + expert + recorder; sim workers driven by the expert record demonstrations to MCAP;
BC trains offline from the recording; student and expert are evaluated on the same (unseen) seeds; the
controls (text-only and image-only embeddings re-encoded from the same demonstrations, colour-only prompts
from their own demonstrations) are trained and evaluated the same way; the report is written; everything
stops. The orchestrator's session is the mesh's hub (no router).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from common.cli import to_dict
from common.errors import RuntimeFailure
from common.machine import describe
from common.task import get_profile
from common.vocab import EmbeddingKind, PromptStyle
from services.evaluator.service import EpisodeCollector, EvaluationError
from services.stack import description
from services.stack.config import EvalConfig, PipelineConfig
from services.stack.evaluate import evaluate
from services.stack.launcher import Launcher, LaunchError, hub_session

log = logging.getLogger(__name__)


class PipelineError(RuntimeFailure):
    """A stage failed; the message names the stage and points at the log of the service that failed."""


@dataclasses.dataclass(frozen=True)
class Variant:
    """One student trained and evaluated: the paper's setting or a control."""

    label: str
    """Policy label in the report."""
    kind: str
    """Embedding kind (common.vocab.EMBEDDING_KINDS)."""
    prompt_style: str
    """Instruction style of its demonstrations and of its evaluation."""
    short: str
    """Name in progress lines."""
    model: str = ""
    """Encoder model of this student; empty: the pipeline's model."""


PAPER_VARIANT = Variant("student (joint, spatial prompt)", EmbeddingKind.JOINT, PromptStyle.SPATIAL, "joint")
CONTROLS = (
    Variant("control (text-only embedding)", EmbeddingKind.TEXT, PromptStyle.SPATIAL, "text-only"),
    Variant("control (image-only embedding)", EmbeddingKind.IMAGE, PromptStyle.SPATIAL, "image-only"),
    Variant("control (joint, color-only prompt)", EmbeddingKind.JOINT, PromptStyle.COLOR_ONLY, "color-only"),
)


class StageUI:
    """Progress of each stage: a rich progress bar on a terminal, log lines otherwise."""

    def __init__(self, progress=None) -> None:
        self.progress = progress
        self.times: dict[str, float] = {}

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Callable[[int, int], None]]:
        t0 = time.monotonic()
        task = self.progress.add_task(name, total=total) if self.progress is not None else None
        log.info("stage %s: started", name)

        def update(done: int, successes: int = -1) -> None:
            if task is not None:
                extra = f" ({successes}/{done} succeeded)" if successes >= 0 else ""
                self.progress.update(task, completed=done, description=name + extra)

        try:
            yield update
        finally:
            self.times[name] = round(time.monotonic() - t0, 1)
            if task is not None:
                self.progress.update(task, completed=total if total is not None else 1, total=total or 1)
            log.info("stage %s: %.1f s", name, self.times[name])


def run_name(out: Path) -> str:
    """A bus run name from the run directory's name (key chunks allow [A-Za-z0-9_.-])."""
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", out.resolve().name) or "pipeline"


class Pipeline:
    """One execution of the experiment; ``run()`` returns the report's paths."""

    def __init__(self, cfg: PipelineConfig, stop: threading.Event, ui: StageUI | None = None) -> None:
        self.cfg = cfg
        self.stop = stop
        self.ui = ui or StageUI()
        self.out = Path(cfg.out)
        self.run = run_name(self.out)
        self.results: dict[str, list[dict[str, Any]]] = {}
        self.trained: dict[str, dict[str, Any]] = {}
        self.notes: list[str] = []

    # --- the stages -------------------------------------------------------------------------------

    def execute(self) -> dict[str, Path]:
        self.out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        variants = [PAPER_VARIANT, *(CONTROLS if self.cfg.controls else ())]
        with self.mesh():
            demos = {"spatial": self.collect("spatial")}
            if any(v.prompt_style == "color-only" for v in variants):
                demos["color-only"] = self.collect("color-only")
            self.launcher.stop()  # encoder(s), expert: each evaluation below starts what it needs
            for v in variants:
                self.train(v, demos[v.prompt_style])
            self.results[f"expert ({self.cfg.expert_policy})"] = self.evaluate_expert()
            for v in variants:
                self.results[v.label] = self.evaluate_student(v)
        wall = time.monotonic() - t0
        return self.report(wall)

    @contextmanager
    def mesh(self) -> Iterator[None]:
        """The hub session and the launcher of this run's children (configs and logs under --out)."""
        with (
            hub_session() as (session, hub),
            Launcher(self.out / "logs", hub, config_dir=self.out / "configs") as launcher,
        ):
            self.session, self.launcher = session, launcher
            yield

    def collect(self, prompt_style: str) -> Path:
        """Expert-driven sim workers; the recorder writes everything the run carries to MCAP."""
        cfg = self.cfg
        run = f"{self.run}-demos" + ("" if prompt_style == "spatial" else "-color")
        mcap_dir = self.out / ("demos" if prompt_style == "spatial" else "demos-color-only")
        if mcap_dir.exists():
            # A rerun of the pipeline replaces its outputs (the recorder never overwrites a file).
            for old in mcap_dir.glob("*.mcap"):
                old.unlink()
        services, workers = description.demonstrations(cfg, run, prompt_style, mcap_dir)
        names, sims = [svc.name for svc in services], [svc.name for svc in workers]
        with self.ui.stage(f"demos {prompt_style}: start services"):
            for svc in services:
                self.launcher.start_service(svc)
            for svc in services:
                self.launcher.wait_alive(self.session, run, svc.kind, 1, 300, self.stop, names=names)
        collector = EpisodeCollector(self.session, run, "expert", cfg.train_seed, cfg.train_episodes)
        try:
            with self.ui.stage(f"demos {prompt_style}: expert episodes", cfg.train_episodes) as update:
                for svc in workers:
                    self.launcher.start_service(svc)
                deadline = time.monotonic() + cfg.timeout_s
                while not (collector.done and all(not self.launcher.children[n].alive() for n in sims)):
                    if self.stop.is_set():
                        raise PipelineError("stopped while collecting demonstrations")
                    if time.monotonic() > deadline:
                        raise PipelineError(
                            f"demonstrations: {len(collector.records)}/{cfg.train_episodes} "
                            f"episodes after {cfg.timeout_s:.0f} s; see {self.out / 'logs'}"
                        )
                    if collector.drain(0.5):
                        update(len(collector.records), collector.successes)
                    self.launcher.check([*names, *sims])
        finally:
            collector.close()
        self.results[f"expert demonstrations ({prompt_style})"] = collector.sorted_records()
        # SIGTERM makes the recorder flush and close the MCAP file.
        with self.ui.stage(f"demos {prompt_style}: close recording"):
            self.launcher.stop([*sims, *names], timeout_s=60)
        if not list(mcap_dir.glob("*.mcap")):
            raise PipelineError(
                f"the recorder wrote nothing in {mcap_dir}; see {self.out / 'logs' / (services[-1].name + '.log')}"
            )
        return mcap_dir

    def train(self, v: Variant, demos: Path) -> None:
        """BC from the recording (re-encoded first for image/text-only controls)."""
        slug = _slug(v)
        model = v.model or self.cfg.model
        data = demos
        if v.kind != "joint" or model != self.cfg.model:
            data = self.out / f"demos-{slug}.mcap"
            if data.exists():
                data.unlink()
            with self.ui.stage(f"re-encode demos: {v.short}"):
                files = [str(p) for p in sorted(demos.glob("*.mcap"))]
                self._job(description.reencode(f"reencode-{slug}", files, data, model, v.kind, self.cfg.deterministic))
        ckpt_dir = self.out / f"bc-{slug}"
        with self.ui.stage(f"train BC {v.short}"):
            self._job(
                description.train(
                    f"train-{slug}", [str(data)], ckpt_dir, self.cfg.epochs, model, self.cfg.profile, v.prompt_style
                )
            )
        self.trained[v.label] = {
            "checkpoint": str(ckpt_dir),
            "data": str(data),
            "kind": v.kind,
            "prompt_style": v.prompt_style,
            "model": model,
        }

    def _eval_config(self, name: str, driver: str, **settings: Any) -> EvalConfig:
        """An embedded evaluation of this pipeline: its seed, episodes, profile, workers and deadline."""
        cfg = self.cfg
        return EvalConfig(
            run=f"{self.run}-eval-{name}",
            driver=driver,
            episodes=cfg.eval_episodes,
            seed=cfg.eval_seed,
            profile=cfg.profile,
            num_workers=cfg.num_workers,
            num_envs=cfg.envs_for(cfg.eval_episodes),
            timeout_s=cfg.timeout_s,
            embedded="always",
            deterministic=cfg.deterministic,
            **settings,
        )

    def evaluate_expert(self) -> list[dict[str, Any]]:
        cfg = self.cfg
        ecfg = self._eval_config(
            "expert", "expert", expert_policy=cfg.expert_policy, expert_checkpoint=cfg.expert_checkpoint
        )
        with self.ui.stage("evaluate expert", cfg.eval_episodes) as update:
            return self._evaluate(ecfg, update)

    def evaluate_student(self, v: Variant) -> list[dict[str, Any]]:
        cfg = self.cfg
        ecfg = self._eval_config(
            _slug(v),
            "student",
            prompt_style=v.prompt_style,
            checkpoint=Path(self.trained[v.label]["checkpoint"]),
            model=v.model or cfg.model,
            embedding_kind=v.kind,
        )
        with self.ui.stage(f"evaluate student {v.short}", cfg.eval_episodes) as update:
            return self._evaluate(ecfg, update)

    def report(self, wall_s: float) -> dict[str, Path]:
        from services.evaluator import report as report_mod

        meta = pipeline_meta(self.cfg)
        results = {k: v for k, v in self.results.items() if not k.startswith("expert demonstrations")}
        history = Path(self.trained[PAPER_VARIANT.label]["checkpoint"]) / "bc_loss.csv"
        demos = {k: _demo_summary(v) for k, v in self.results.items() if k.startswith("expert demonstrations")}
        extras = {
            "wall_time_s": round(wall_s, 1),
            "stage_times_s": dict(self.ui.times),
            "bus_run": self.run,
            "demonstrations": demos,
            "students": self.trained,
            "pipeline_config": to_dict(self.cfg),
        }
        if self.notes:
            extras["notes"] = list(self.notes)
        paths = report_mod.write_report(
            self.out, results, meta, bc_history_csv=history if history.is_file() else None, extras=extras
        )
        (self.out / "pipeline.json").write_text(
            json.dumps({"report": {k: str(p) for k, p in paths.items()}, **extras}, indent=2, default=str)
        )
        return paths

    # --- helpers ----------------------------------------------------------------------------------

    def _evaluate(self, ecfg: EvalConfig, update: Callable[..., None]) -> list[dict[str, Any]]:
        try:
            return evaluate(
                self.session, ecfg, self.stop, self.launcher, progress=lambda done, total, ok: update(done, ok)
            )
        except EvaluationError as exc:
            raise PipelineError(f"evaluation {ecfg.run}: {exc}") from None

    def _job(self, svc: description.Service) -> None:
        """Run one job of the stack (reencode, train) to its end."""
        try:
            self.launcher.run_job(svc, self.cfg.timeout_s, self.stop)
        except LaunchError as exc:
            raise PipelineError(str(exc)) from None


def _slug(v: Variant) -> str:
    model = re.sub(r"[^A-Za-z0-9_.\-]", "_", v.model) + "-" if v.model else ""
    return f"{model}{v.kind}-{v.prompt_style}"


def _demo_summary(records: list[dict[str, Any]]) -> dict[str, Any]:
    from services.evaluator.metrics import summarize

    s = summarize(records)
    return {
        "episodes": s["n"],
        "successes": s["successes"],
        "success_rate": s["success_rate"],
        "steps_mean": s["steps_success"]["mean"],
        "steps_total": int(sum(r["steps"] for r in records)),
    }


def pipeline_meta(cfg: PipelineConfig) -> dict[str, Any]:
    from common import __version__

    return {
        "encoder_model": cfg.model,
        "is_tiny": cfg.model.startswith("tiny-"),
        "profile": cfg.profile,
        "prompt_style": "spatial (paper); controls: color-only, text-only, image-only" if cfg.controls else "spatial",
        "seed": cfg.eval_seed,
        "train_episodes": cfg.train_episodes,
        "eval_episodes": cfg.eval_episodes,
        "vlnav_version": __version__,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": describe(),
        "train_seed": cfg.train_seed,
        "expert": cfg.expert_policy,
        "expert actions": cfg.expert_actions if cfg.expert_policy == "ppo" else "deterministic",
        "instruction update": str(get_profile(cfg.profile).instruction_update),
        "wrong sphere ends the episode": get_profile(cfg.profile).wrong_sphere_ends,
        "sim workers x envs": f"{cfg.num_workers} x {cfg.num_envs or 'auto'}",
        "bc epochs": cfg.epochs,
    }
