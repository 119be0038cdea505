"""`vlnav pipeline`: the whole experiment on one machine, every service its own process on a peer mesh.

Stages: start encoder + expert + recorder; sim workers driven by the expert record demonstrations to MCAP;
BC trains offline from the recording; student and expert are evaluated on the same (unseen) seeds; the
controls (text-only and image-only embeddings re-encoded from the same demonstrations, colour-only prompts
from their own demonstrations) are trained and evaluated the same way; the report is written
(services/experiments/pipeline_report.py); everything stops. The orchestrator's session is the mesh's hub (no router).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from vlnav.common import bus, dataset, fingerprint
from vlnav.common.config import save_config, to_dict
from vlnav.common.errors import UserError
from vlnav.common.progress import ProgressBoard
from vlnav.services.evaluator import EpisodeCollector, EvaluationError
from vlnav.services.experiments import dagger, reencode
from vlnav.services.experiments.config import PipelineConfig, ledger_settings, step_limit
from vlnav.services.experiments.errors import PipelineError
from vlnav.services.experiments.pipeline_report import EVAL_RECORDINGS, demos_key, write_report
from vlnav.services.experiments.variants import (
    BUDGET_VARIANT,
    CONTROLS,
    PAPER_VARIANT,
    Variant,
    memory_variant,
    student_label,
    with_memory,
)
from vlnav.services.stack import description
from vlnav.services.stack.config import EvalConfig
from vlnav.services.stack.evaluate import RecordingIncomplete, drain_recorders, evaluate
from vlnav.services.stack.launcher import Launcher, LaunchError, hub_session
from vlnav.services.stack.ledger import Ledger, prepare_run_dir

log = logging.getLogger(__name__)


START_TIMEOUT_S = 900.0
"""How long a stage waits for its services' liveliness tokens (a child that exits fails the wait at once): an
So400M-size encoder on a shared 2-core CPU spends minutes building its 878 M weights and checking its
deterministic calls before it joins the bus."""


class StageUI:
    """Progress of each stage (common.progress: a bar on a terminal, plain progress lines otherwise, so a
    redirected run shows where it is) and how long each took."""

    def __init__(self, board: ProgressBoard | None = None) -> None:
        self.board = board if board is not None else ProgressBoard(enabled=False)

    @property
    def times(self) -> dict[str, float]:
        return self.board.times

    @contextmanager
    def stage(self, name: str, total: int | None = None) -> Iterator[Callable[..., None]]:
        log.info("stage %s: started", name)
        with self.board.stage(name, total, unit="episodes" if total else "") as st:

            def update(done: int, successes: int = -1) -> None:
                st.update(done, note=f"{successes}/{done} succeeded" if successes >= 0 else None)

            yield update
        log.info("stage %s: %.1f s", name, self.times[name])

    def times_of(self, name: str) -> dict[str, float]:
        """What stage ``name`` and its parts ("<name>: <part>") took: what the ledger keeps for --resume."""
        return {k: v for k, v in self.times.items() if k == name or k.startswith(f"{name}: ")}

    def reused(self, name: str, entry: Mapping[str, Any], total: int | None = None, note: str | None = None) -> None:
        """Stage ``name`` taken from an earlier run (its ledger ``entry``): its times are the original run's."""
        log.info("stage %s: reused (finished %s)", name, entry.get("finished", "?"))
        unit = "episodes" if total else ""
        self.board.reused(name, entry.get("times_s") or {}, entry.get("finished"), total or 0, total, unit, note)


CONFIG_FILE = "pipeline-config.json"
"""The resolved config of a run, in its directory: `vlnav pipeline --config <out>/pipeline-config.json`."""

DEMO_INPUTS = (
    "model",
    "profile",
    "train_episodes",
    "train_seed",
    "expert_policy",
    "expert_checkpoint",
    "expert_actions",
    "deterministic",
)
"""The settings a demonstration recording depends on (sim workers and envs do not change it: tested)."""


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
        self.batching: set[str] = set()
        """How this run's encoders called their model, as each said on the bus (Encoder.batching)."""

    # --- the stages -------------------------------------------------------------------------------

    @property
    def expert_label(self) -> str:
        return f"expert ({self.cfg.expert_policy})"

    def open_run_dir(self) -> None:
        """Refuse or clear an earlier run in --out as the options say; the ledger; the resolved config,
        from which `vlnav pipeline --config <out>/pipeline-config.json` repeats the run."""
        prepare_run_dir(self.out, self.cfg.overwrite, self.cfg.resume)
        self.out.mkdir(parents=True, exist_ok=True)
        self.ledger = Ledger(self.out, self.cfg.resume)
        save_config(dataclasses.replace(self.cfg, resume=False, overwrite=False), self.out / CONFIG_FILE)

    def execute(self) -> dict[str, Path]:
        check_expert_seed(self.cfg)
        self.open_run_dir()
        t0 = time.monotonic()
        variants = self.bc_variants()
        with self.mesh():
            demos = {"spatial": self.given_demos() or self.collect("spatial")}
            if any(v.prompt_style == "color-only" for v in variants):
                demos["color-only"] = self.collect("color-only")
            self.launcher.stop()  # encoder(s), expert: each evaluation below starts what it needs
            for v in variants:
                self.train(v, *demos[v.prompt_style])
            students = [(v, seed) for v in variants for seed in range(self.cfg.bc_seeds)]
            if self.cfg.dagger_iterations:
                seeds = range(self.cfg.bc_seeds)
                chains = [(b, k) for b in self.dagger_bases() for k in seeds]
                in_parallel(self, [(dagger.run_chain, (self, b, k, *demos["spatial"])) for b, k in chains])
                students += [(v, k) for b, k in chains for v in self.dagger_variants(b)]
                # BC given as many expert episodes as DAgger's demonstrations and iterations together.
                budget = self.collect("spatial", dagger.episode_budget(self.cfg))
                for v in self.budget_variants():
                    self.train(v, *budget)
                    students += [(v, k) for k in seeds]
            self.results[self.expert_label] = self.evaluate_expert()
            # Several student stacks at once: one stack's step waits on its round trip (sims, encoder,
            # student) most of the time, so another's fills the cores; records do not depend on it.
            records = in_parallel(self, [(self.evaluate_student, (v, seed)) for v, seed in students])
            for (v, seed), recs in zip(students, records, strict=True):
                self.results[student_label(v, seed)] = recs
        wall = time.monotonic() - t0
        return write_report(self, wall)

    def dagger_bases(self) -> list[Variant]:
        """The BC students a DAgger chain starts from: the paper's setting, and with --context K the student
        with memory (its chain's students keep the memory)."""
        if not self.cfg.dagger_iterations:
            return []
        if self.cfg.context == 1:
            return [PAPER_VARIANT]
        return [PAPER_VARIANT, memory_variant(self.cfg.context)]

    def dagger_variants(self, base: Variant = PAPER_VARIANT) -> list[Variant]:
        """The students of DAgger iterations 1..N from ``base`` (the last one is the report's DAgger setting)."""
        return [dagger.variant(base, i, self.cfg.dagger_online) for i in range(1, self.cfg.dagger_iterations + 1)]

    def budget_variants(self) -> list[Variant]:
        """BC at DAgger's label budget, one per chain: the paper's setting's, and the memory student's."""
        return [
            BUDGET_VARIANT if b.context == 1 else with_memory(BUDGET_VARIANT, b.context) for b in self.dagger_bases()
        ]

    def bc_variants(self) -> list[Variant]:
        """The students BC trains on the demonstrations: the paper's setting, its controls, one with memory."""
        variants = [PAPER_VARIANT, *(CONTROLS if self.cfg.controls else ())]
        if self.cfg.context > 1:
            variants.append(memory_variant(self.cfg.context))
        return variants

    def settings(self) -> list[Variant]:
        """The settings of the report's table: the BC students, DAgger's last iteration and BC at its budget."""
        lasts = [self.dagger_variants(b)[-1] for b in self.dagger_bases()]
        return self.bc_variants() + lasts + self.budget_variants()

    @contextmanager
    def mesh(self) -> Iterator[None]:
        """The hub session and the launcher of this run's children (configs and logs under --out)."""
        with (
            hub_session() as (session, hub),
            Launcher(self.out / "logs", hub, config_dir=self.out / "configs") as launcher,
        ):
            self.session, self.launcher = session, launcher
            yield

    def given_demos(self) -> tuple[Path, str] | None:
        """--demos: the recording to learn from instead of collecting one, with its fingerprint."""
        if self.cfg.demos is None:
            return None
        files = dataset.expand([self.cfg.demos])
        encoded_by = dataset.recorded_model(files)
        if encoded_by not in (None, self.cfg.encoder.model):
            raise UserError(
                f"--demos {self.cfg.demos} was encoded with {encoded_by!r}, not --encoder.model {self.cfg.encoder.model!r}: "
                f"give --model {encoded_by} (or re-encode it with vlnav reencode)"
            )
        self.notes.append(f"demonstrations reused from {self.cfg.demos}")
        return self.cfg.demos, fingerprint.of_json({str(f): fingerprint.of_file(f) for f in files})

    def collect(self, prompt_style: str, episodes: int | None = None) -> tuple[Path, str]:
        """Expert-driven sim workers; the recorder writes everything the run carries to MCAP. Returns the
        recording's folder and the fingerprint of its files. ``episodes`` other than --train-episodes: a
        larger set of the same seed (its first episodes are the demonstrations'), in a folder of its own."""
        cfg = self.cfg if episodes is None else dataclasses.replace(self.cfg, train_episodes=episodes)
        suffix = "" if episodes is None else f"-{episodes}"
        mcap_dir = self.out / (("demos" if prompt_style == "spatial" else "demos-color-only") + suffix)
        stage = f"demos-{prompt_style}{suffix}"
        key = demos_key(prompt_style, episodes)
        inputs = {"stage": stage, **ledger_settings(cfg, *DEMO_INPUTS), **step_limit(cfg)}
        entry = self.ledger.done(stage, inputs)
        title = f"demos {prompt_style}{suffix}"
        if entry is not None:
            self.results[key] = entry["result"]
            self.ui.reused(title, entry, len(entry["result"]), _succeeded(entry["result"]))
            return mcap_dir, entry["outputs_sha256"]
        run = f"{self.run}-demos" + ("" if prompt_style == "spatial" else "-color") + suffix
        services, workers = description.demonstrations(cfg, run, prompt_style, mcap_dir)
        self.results[key] = self.record_stage(
            title,
            run,
            services,
            workers,
            "expert",
            cfg.train_seed,
            cfg.train_episodes,
            mcap_dir,
        )
        files = sorted(mcap_dir.glob("*.mcap"))
        return mcap_dir, self.ledger.record(stage, inputs, files, self.results[key], self.ui.times_of(title))

    def record_stage(
        self,
        name: str,
        run: str,
        services: list[description.Service],
        workers: list[description.Service],
        driver: str,
        seed: int,
        episodes: int,
        mcap_dir: Path,
        supervisor: dagger.OnlineLearner | None = None,
    ) -> list[dict[str, Any]]:
        """Start ``services``, then ``workers`` driven by ``driver``; collect their episodes; hold the stage
        until the recorder confirms every step on disk (obs, emb and the expert's actions: what BC learns
        from); stop everything. Returns the episode records.

        ``supervisor`` (online DAgger) looks after the services it names instead of the stage's checks: its
        ``tick`` runs at every turn of the loop, its ``finish`` once the episodes are in, before the recording
        closes."""
        if mcap_dir.exists():
            # A rerun of the pipeline replaces its outputs (the recorder never overwrites a file).
            for old in mcap_dir.glob("*.mcap"):
                old.unlink()
        names, sims = [svc.name for svc in services], [svc.name for svc in workers]
        checked = [n for n in [*names, *sims] if supervisor is None or n not in supervisor.names]
        with self.ui.stage(f"{name}: start services"):
            for svc in services:
                self.launcher.start_service(svc)
            for svc in services:
                assert svc.kind is not None  # the stage's services run until stopped, each declaring a token
                self.launcher.wait_alive(self.session, run, svc.kind, 1, START_TIMEOUT_S, self.stop, names=names)
            self.note_batching(run)
        collector = EpisodeCollector(self.session, run, driver, seed, episodes)
        try:
            with self.ui.stage(f"{name}: {driver} episodes", episodes) as update:
                for svc in workers:
                    self.launcher.start_service(svc)
                deadline = time.monotonic() + self.cfg.timeout_s
                while not (collector.done and all(not self.launcher.children[n].alive() for n in sims)):
                    if self.stop.is_set():
                        raise PipelineError(f"{name}: stopped while collecting episodes")
                    if time.monotonic() > deadline:
                        raise PipelineError(
                            f"{name}: {len(collector.records)}/{episodes} "
                            f"episodes after {self.cfg.timeout_s:.0f} s; see {self.out / 'logs'}"
                        )
                    if collector.drain(0.5):
                        update(len(collector.records), collector.successes)
                    self.launcher.check(checked)
                    if supervisor is not None:
                        supervisor.tick()
        finally:
            collector.close()
        records = collector.sorted_records()
        if supervisor is not None:
            with self.ui.stage(f"{name}: final policy"):
                supervisor.finish(sum(int(r["steps"]) for r in records))
        with self.ui.stage(f"{name}: close recording"):
            # "The sims are done" is not "recorded": the drain barrier holds the stage until the recorder
            # confirms every step of every episode is on disk; then SIGTERM makes it close the MCAP file.
            recorder_ids = [s.config.ident for s in services if s.kind == "recorder"]
            try:
                drain_recorders(self.session, run, records, ("obs", "emb", "act/expert"), expect=recorder_ids)
            except EvaluationError as exc:
                raise PipelineError(f"{name}: {exc}; see {self.out / 'logs'}") from None
            self.launcher.stop([*sims, *names], timeout_s=60)
        if not list(mcap_dir.glob("*.mcap")):
            raise PipelineError(
                f"{name}: the recorder wrote nothing in {mcap_dir}; "
                f"see {self.out / 'logs' / (services[-1].name + '.log')}"
            )
        return records

    def note_batching(self, run: str) -> None:
        """Keep how the encoders of ``run`` call their model (their info replies); an encoder that fell back
        to one row per call is said on the terminal and in the report's notes."""
        for info in bus.query_info(self.session, run):
            stats = info.get("stats") if info.get("service") == "encoder" else None
            batching = stats.get("batching") if isinstance(stats, dict) else None
            if isinstance(batching, str) and batching not in self.batching:
                self.batching.add(batching)
                if "fallback" in batching:
                    log.warning("encoder %s: %s", info.get("id"), batching)
                    self.notes.append(f"encoder of {run}: {batching}")

    def train(self, v: Variant, demos: Path, demos_sha256: str) -> None:
        """BC from the recording (re-encoded first for image/text-only controls), once per BC seed."""
        slug = v.slug
        model = v.model or self.cfg.encoder.model
        data, data_sha256 = demos, demos_sha256
        if v.embedding_kind != "joint" or model != self.cfg.encoder.model:
            data = self.out / f"demos-{slug}.mcap"
            # Only the hash of these inputs is kept (the ledger); "kind" stays as it was so that resuming a run
            # made before vlnav spelt it embedding_kind reuses its re-encoded demonstrations.
            embedding_kind, deterministic = v.embedding_kind, self.cfg.encoder.deterministic
            inputs = {"demos": demos_sha256, "model": model, "kind": embedding_kind, "deterministic": deterministic}
            entry = self.ledger.done(f"reencode-{slug}", inputs)
            title = f"re-encode demos: {v.short}"
            if entry is None:
                if data.exists():
                    data.unlink()
                with self.ui.stage(title):
                    files = [str(p) for p in dataset.expand([demos])]
                    self._job(
                        reencode.service(
                            f"reencode-{slug}", files, data, model, v.embedding_kind, self.cfg.encoder.deterministic
                        )
                    )
                data_sha256 = self.ledger.record(f"reencode-{slug}", inputs, [data], times=self.ui.times_of(title))
            else:
                self.ui.reused(title, entry)
                data_sha256 = entry["outputs_sha256"]
        # The seeds' trainings at once: each is a process that mostly starts up and reads the recording.
        in_parallel(
            self, [(self.train_student, (v, seed, [(data, data_sha256)], model)) for seed in range(self.cfg.bc_seeds)]
        )

    def train_student(self, v: Variant, seed: int, data: list[tuple[Path, str]], model: str | None = None) -> Path:
        """BC with seed ``seed`` on the recordings ``data`` ((path, fingerprint) each), unless an earlier run's
        stage with the same inputs is reused; the student is registered for the report. Its checkpoint dir."""
        slug = v.slug
        model = model or v.model or self.cfg.encoder.model
        ckpt_dir = self.out / f"bc-{slug}" / f"seed{seed}"
        stage = f"train-{slug}-seed{seed}"
        digests = [sha for _, sha in data]
        inputs = {"data": digests[0] if len(digests) == 1 else digests, "epochs": self.cfg.epochs, "seed": seed}
        inputs |= {"model": model, "profile": self.cfg.profile, "prompt_style": v.prompt_style}
        if v.context > 1:
            inputs["context"] = v.context
        title = f"train BC {v.short} seed {seed}"
        entry = self.ledger.done(stage, inputs)
        if entry is not None:
            self.ui.reused(title, entry)
        else:
            with self.ui.stage(title):
                self._job(
                    description.train(
                        stage,
                        [str(path) for path, _ in data],
                        ckpt_dir,
                        self.cfg.epochs,
                        model,
                        self.cfg.profile,
                        v.prompt_style,
                        seed=seed,
                        context=v.context,
                    )
                )
            outputs = [ckpt_dir / "model.safetensors", ckpt_dir / "bc_loss.csv"]
            self.ledger.record(stage, inputs, outputs, times=self.ui.times_of(title))
        return self.register_student(v, seed, ckpt_dir, data, model)

    def register_student(
        self, v: Variant, seed: int, ckpt_dir: Path, data: list[tuple[Path, str]], model: str | None = None
    ) -> Path:
        """Enter a trained student (its checkpoint ``ckpt_dir``, learnt from ``data``) for the evaluations and
        the report; returns ``ckpt_dir``."""
        model = model or v.model or self.cfg.encoder.model
        self.trained[student_label(v, seed)] = {
            "setting": v.label,
            "seed": seed,
            "checkpoint": str(ckpt_dir),
            "data": ", ".join(str(path) for path, _ in data),
            "embedding_kind": v.embedding_kind,
            "prompt_style": v.prompt_style,
            "model": model,
            **_checkpoint_facts(ckpt_dir),
        }
        return ckpt_dir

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
            start_timeout_s=START_TIMEOUT_S,
            embedded="always",
            deterministic=cfg.encoder.deterministic,
            max_episode_steps=cfg.max_episode_steps,
            record=self.out / EVAL_RECORDINGS / f"eval-{name}" if self._records(name) else None,
            **settings,
        )

    def _records(self, name: str) -> bool:
        """Whether --record-evaluations records the evaluation ``name`` (expert, <slug>-seed<k>)."""
        mode = self.cfg.record_evaluations
        return mode == "all" or (mode == "first-seed" and (name == "expert" or name.endswith("-seed0")))

    def evaluate_expert(self) -> list[dict[str, Any]]:
        cfg = self.cfg
        ecfg = self._eval_config(
            "expert", "expert", expert_policy=cfg.expert_policy, expert_checkpoint=cfg.expert_checkpoint
        )
        return self._evaluate(ecfg, "evaluate expert")

    def evaluate_student(self, v: Variant, seed: int) -> list[dict[str, Any]]:
        cfg = self.cfg
        ecfg = self._eval_config(
            f"{v.slug}-seed{seed}",
            "student",
            prompt_style=v.prompt_style,
            checkpoint=Path(self.trained[student_label(v, seed)]["checkpoint"]),
            model=v.model or cfg.encoder.model,
            embedding_kind=v.embedding_kind,
        )
        return self._evaluate(ecfg, f"evaluate student {v.short} seed {seed}")

    # --- helpers ----------------------------------------------------------------------------------

    def _evaluate(self, ecfg: EvalConfig, title: str) -> list[dict[str, Any]]:
        """The records of the evaluation ``ecfg`` (the progress stage ``title``), or an earlier run's."""
        stage = ecfg.run.removeprefix(self.run + "-")
        # Recording a run changes none of its results.
        ignored = ("timeout_s", "start_timeout_s", "run", "record", "max_episode_steps")
        inputs = {k: str(v) for k, v in to_dict(ecfg).items() if k not in ignored} | step_limit(ecfg)
        if ecfg.checkpoint is not None:
            inputs["weights"] = fingerprint.of_file(Path(ecfg.checkpoint) / "model.safetensors")
        entry = self.ledger.done(stage, inputs)
        if entry is not None:
            self.ui.reused(title, entry, len(entry["result"]), _succeeded(entry["result"]))
            return entry["result"]
        with self.ui.stage(title, ecfg.episodes) as update:
            records = self._run_evaluation(ecfg, update)
        self.ledger.record(stage, inputs, [], records, self.ui.times_of(title))
        return records

    def _run_evaluation(self, ecfg: EvalConfig, update: Callable[..., None]) -> list[dict[str, Any]]:
        if ecfg.record is not None:
            for old in Path(ecfg.record).glob("*.mcap"):  # a redone stage replaces its recording
                old.unlink()
        try:
            return evaluate(
                self.session, ecfg, self.stop, self.launcher, progress=lambda done, total, ok: update(done, ok)
            )
        except RecordingIncomplete as exc:
            # The records come from the episode events, not the recording: the results stand, the pictures
            # drawn from the recording may lack the last steps, and the report says so.
            log.warning("evaluation %s: %s", ecfg.run, exc)
            self.notes.append(f"evaluation {ecfg.run}: its recording is incomplete ({exc})")
            return exc.records
        except EvaluationError as exc:
            raise PipelineError(f"evaluation {ecfg.run}: {exc}") from None

    def _job(self, svc: description.Service) -> None:
        """Run one job of the stack (reencode, train) to its end."""
        try:
            self.launcher.run_job(svc, self.cfg.timeout_s, self.stop)
        except LaunchError as exc:
            raise PipelineError(str(exc)) from None


def in_parallel(pipe: Pipeline, calls: list[tuple[Callable[..., Any], tuple[Any, ...]]]) -> list[Any]:
    """``fn(*args)`` of each call, at most ``--parallel`` at once, results in order; the first failure stops
    the others (through the run's stop event) and is raised."""
    with ThreadPoolExecutor(pipe.cfg.parallel, thread_name_prefix="stage") as pool:
        futures = [pool.submit(fn, *args) for fn, args in calls]
        try:
            return [f.result() for f in futures]
        except BaseException:
            pipe.stop.set()  # the other jobs stop too, and their children with them
            raise


def check_expert_seed(cfg: PipelineConfig) -> None:
    """A UserError when the evaluation seed is the PPO expert's training seed: its training episodes would be
    the evaluation episodes (the sidecar JSON of the checkpoint records the seed)."""
    if cfg.expert_policy != "ppo":
        return
    from vlnav.services.expert import default_checkpoint

    sidecar = Path(cfg.expert_checkpoint or default_checkpoint(cfg.profile)).with_suffix(".json")
    try:
        seed = json.loads(sidecar.read_text())["train"]["seed"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # no record of it: nothing to check against
    if seed == cfg.eval_seed:
        raise UserError(
            f"--eval-seed {cfg.eval_seed} is the seed the PPO expert was trained on ({sidecar.name}): "
            "choose another, so that evaluation episodes are unseen"
        )


def _checkpoint_facts(ckpt_dir: Path) -> dict[str, Any]:
    """Fingerprints and training outcome of a BC checkpoint (its weights file and config.json)."""
    facts: dict[str, Any] = {"weights_sha256": fingerprint.of_file(ckpt_dir / "model.safetensors")}
    try:
        data = json.loads((ckpt_dir / "config.json").read_text()).get("training_data", {})
    except (OSError, ValueError):
        return facts
    recipe = dict(data.get("config", {}))
    recipe["gradient_steps"] = data.get("gradient_steps")
    facts.update(
        data_sha256=data.get("data_sha256"),
        best_epoch=data.get("best_epoch"),
        val_loss=data.get("val_loss"),
        train_loss=data.get("train_loss"),
        recipe=recipe,
    )
    return facts


def _succeeded(records: list[dict[str, Any]]) -> str:
    return f"{sum(r['outcome'] == 'success' for r in records)}/{len(records)} succeeded"
