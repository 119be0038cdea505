"""DAgger on the bus (Ross, Gordon and Bagnell 2011) as stages of `vlnav pipeline --dagger-iterations N`.

Iteration 0 is the BC student of the paper's setting, trained on the expert's demonstrations. Iteration i
(1..N) records new episodes (seed --train-seed + 100 i) in which the student of iteration i-1 drives while the
expert actor labels every observation batch (it answers whoever drives); each sim worker applies, row by row,
the expert's action instead of the student's with probability beta_i = p ** i (--dagger-beta p; the draws are
seeded, services/sim/worker.py, so a run repeats). BC then retrains from scratch, with the same BC seed, on every
expert label so far: the demonstrations and the recordings of iterations 1..i. Choices of ours, not the paper's
(which has no DAgger): the schedule, retraining from scratch rather than fine-tuning, and the episodes per
iteration. Each BC seed has its own chain. With --context K a second chain starts from the student with memory
(``chain_tag`` keeps its folders, stages and bus runs apart); its students keep the memory.

Online DAgger (``--dagger-online``, services.stack.dagger.OnlineLearner): the iteration also runs
`vlnav learner serve`, started from the student of iteration i-1 with its buffer prefilled from every label so
far (the demonstrations and the recordings of iterations 1..i-1, read by the dataset reader of offline
training); it learns from every (embedding, expert action) pair of the iteration as it streams and publishes
policy updates, which the student driving the sims (`vlnav student --follow`) swaps in between batches. The
learner's final policy is the student of iteration i; nothing is retrained offline. Not bit for bit repeatable:
which step a swap lands on depends on timing. The stage restarts a learner that dies (a restarted one starts
from the same checkpoint and prefill; what the dead one had joined of the iteration is in the recording, and so
in the next iteration's prefill, but not in the restarted learner's buffer).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vlnav.common import bus
from vlnav.services.experiments.config import DAGGER_SEED_STEP, PipelineConfig, ledger_settings, step_limit
from vlnav.services.experiments.errors import PipelineError
from vlnav.services.experiments.variants import Variant, student_label
from vlnav.services.stack import description

log = logging.getLogger(__name__)

ONLINE_NOTE = "online DAgger: not bit-for-bit repeatable (policy swaps land at timing-dependent steps)"
"""How the report labels an online run."""

if TYPE_CHECKING:
    from vlnav.services.experiments.pipeline import Pipeline


def beta(cfg: PipelineConfig, iteration: int) -> float:
    """The probability that a step of ``iteration`` (1..N) applies the expert's action."""
    return float(cfg.dagger_beta**iteration)


def episode_budget(cfg: PipelineConfig) -> int:
    """Expert-labelled episodes of a DAgger student: the demonstrations' and every iteration's."""
    return cfg.train_episodes + cfg.dagger_iterations * cfg.dagger_episodes


def episode_seed(cfg: PipelineConfig, iteration: int) -> int:
    return cfg.train_seed + DAGGER_SEED_STEP * iteration


def variant(base: Variant, iteration: int, online: bool = False) -> Variant:
    """The student of ``iteration`` of the chain that starts from ``base`` as a setting of the report (the last
    one is "DAgger"; "DAgger online" for the online mode, "DAgger with memory" from the student with memory, so
    that no table mistakes one for another). It keeps the base's input: a chain with memory stays one."""
    name, method = ("DAgger online", "dagger-online") if online else ("DAgger", "dagger")
    if base.context > 1:
        name += " with memory"
    setting = base.label[base.label.index("(") :]  # "(joint, spatial prompt[, last K embeddings])"
    return dataclasses.replace(
        base,
        label=f"{name}, iteration {iteration} {setting}",
        short=f"{name} {iteration}",
        method=f"{method}{iteration}",
    )


def chain_tag(base: Variant) -> str:
    """What keeps a chain's folders, stages and bus runs apart from another's: "" for the paper's setting
    (whose names predate memory), ``ctx<K>`` for the chain of the student with memory."""
    return f"ctx{base.context}" if base.context > 1 else ""


def _tagged(name: str, tag: str, sep: str = "-") -> str:
    return f"{name}{sep}{tag}" if tag else name


def run_chain(pipe: Pipeline, base: Variant, seed: int, demos: Path, demos_sha256: str) -> list[dict[str, Any]]:
    """Iterations 1..N of BC seed ``seed``, starting from that seed's BC student of ``base``; returns one
    entry per iteration (its checkpoint, the labels used so far, its episodes' records)."""
    cfg = pipe.cfg
    tag = chain_tag(base)
    checkpoint = Path(pipe.trained[student_label(base, seed)]["checkpoint"])
    demo_records = pipe.results["expert demonstrations (spatial)"]
    labels = sum(int(r["steps"]) for r in demo_records)
    data: list[tuple[Path, str]] = [(demos, demos_sha256)]
    chain = []
    for i in range(1, cfg.dagger_iterations + 1):
        folder = pipe.out / _tagged("dagger", tag) / f"seed{seed}" / f"iter{i}"
        v = variant(base, i, cfg.dagger_online)
        if cfg.dagger_online:
            records, digest, checkpoint, online = collect_online(pipe, v, i, seed, checkpoint, data, folder)
            data.append((folder, digest))
            pipe.register_student(v, seed, checkpoint, data)
            pipe.trained[student_label(v, seed)]["online"] = online
        else:
            records, digest = collect(pipe, tag, i, seed, checkpoint, folder)
            data.append((folder, digest))
            checkpoint = pipe.train_student(v, seed, data)
        labels += sum(int(r["steps"]) for r in records)
        chain.append({"iteration": i, "beta": beta(cfg, i), "checkpoint": str(checkpoint), "labels": labels})
        pipe.trained[student_label(v, seed)].update(labels=labels, iterations=i, beta=beta(cfg, i))
        pipe.results[f"{_tagged('DAgger episodes', tag, ' ')}, iteration {i} · seed {seed}"] = records
    return chain


def collect(
    pipe: Pipeline, tag: str, iteration: int, seed: int, checkpoint: Path, folder: Path
) -> tuple[list[Any], str]:
    """Record one iteration's episodes of the chain ``tag`` (reused by --resume when its inputs are
    unchanged); its records and the fingerprint of its files."""
    stage = f"{_tagged('dagger', tag)}-seed{seed}-iter{iteration}"
    inputs = iteration_inputs(pipe.cfg, stage, iteration, checkpoint)
    entry = pipe.ledger.done(stage, inputs)
    title = f"{_tagged('DAgger', tag, ' ')} seed {seed} iteration {iteration}"
    if entry is not None:
        pipe.ui.reused(title, entry, len(entry["result"]))
        return entry["result"], entry["outputs_sha256"]
    records = record_iteration(pipe, title, _tagged(f"dagger{iteration}", tag), iteration, seed, checkpoint, folder)
    digest = pipe.ledger.record(stage, inputs, sorted(folder.glob("*.mcap")), records, pipe.ui.times_of(title))
    return records, digest


def iteration_inputs(cfg: PipelineConfig, stage: str, iteration: int, checkpoint: Path) -> dict[str, Any]:
    """What an iteration's recording depends on (the ledger's key for --resume): the student it starts
    from, beta, the episodes' seed and count, the encoder, the task and the expert."""
    from vlnav.common import fingerprint

    return {
        "stage": stage,
        "student": fingerprint.of_file(checkpoint / "model.safetensors"),
        "beta": beta(cfg, iteration),
        "seed": episode_seed(cfg, iteration),
        "episodes": cfg.dagger_episodes,
        **ledger_settings(cfg, "model", "profile", "expert_policy", "expert_checkpoint", "deterministic"),
        "expert_actions": cfg.expert_actions,
        **step_limit(cfg),
    }


def record_iteration(
    pipe: Pipeline,
    title: str,
    name: str,
    iteration: int,
    seed: int,
    checkpoint: Path,
    folder: Path,
    online: dict[str, Any] | None = None,
    supervisor: OnlineLearner | None = None,
) -> list[Any]:
    """Run and record one iteration's episodes on bus run <pipeline run>-``name``-s<seed>: the student (from
    ``checkpoint``, or the online learner's updates) drives with the expert mixed in at this iteration's beta;
    its episodes' records."""
    cfg = pipe.cfg
    run = f"{pipe.run}-{name}-s{seed}"
    services, workers = description.dagger_iteration(
        cfg, run, checkpoint, folder, beta(cfg, iteration), episode_seed(cfg, iteration), online=online
    )
    if supervisor is not None:
        supervisor.bind(run, next(s for s in services if s.kind == "learner"))
    return pipe.record_stage(
        title,
        run,
        services,
        workers,
        "student",
        episode_seed(cfg, iteration),
        cfg.dagger_episodes,
        folder,
        supervisor=supervisor,
    )


def collect_online(
    pipe: Pipeline, v: Variant, iteration: int, seed: int, checkpoint: Path, data: list[tuple[Path, str]], folder: Path
) -> tuple[list[Any], str, Path, dict[str, Any]]:
    """Record one iteration of online DAgger: the learner, started from ``checkpoint`` with every label of
    ``data`` in its buffer, learns while the student follows it. Returns the episodes' records, the fingerprint
    of the recording and of the learner's final checkpoint, that checkpoint (the iteration's student), and what
    the learner did (rows joined, policy versions, restarts)."""
    cfg = pipe.cfg
    stage = f"dagger-online-seed{seed}-iter{iteration}"
    out = pipe.out / f"bc-{v.slug}" / f"seed{seed}"
    inputs = {
        **iteration_inputs(cfg, stage, iteration, checkpoint),
        "prefill": [sha for _, sha in data],
        "epochs": cfg.epochs,
        "publish_every": cfg.dagger_publish_every,
    }
    entry = pipe.ledger.done(stage, inputs)
    title = f"DAgger online seed {seed} iteration {iteration}"
    if entry is not None:
        pipe.ui.reused(title, entry, len(entry["result"]["records"]))
        return entry["result"]["records"], entry["outputs_sha256"], out, entry["result"]["online"]
    settings = online_learner_settings(cfg, seed, [path for path, _ in data], out)
    supervisor = OnlineLearner(pipe)
    records = record_iteration(
        pipe,
        title,
        f"dagger{iteration}",
        iteration,
        seed,
        checkpoint,
        folder,
        online=settings,
        supervisor=supervisor,
    )
    online = supervisor.summary(sum(int(r["steps"]) for r in records))
    if online["restarts"] or online["rows_received"] != online["labelled_steps"]:
        pipe.notes.append(
            f"online DAgger seed {seed} iteration {iteration}: the learner was restarted {online['restarts']} time(s); "
            f"its final policy learnt from {online['rows_received']} of the iteration's {online['labelled_steps']} "
            "labelled steps (all of them are in the recording and the next iteration's prefill)"
        )
    files = [*sorted(folder.glob("*.mcap")), out / "model.safetensors", out / "config.json"]
    digest = pipe.ledger.record(stage, inputs, files, {"records": records, "online": online}, pipe.ui.times_of(title))
    return records, digest, out, online


def online_learner_settings(cfg: PipelineConfig, seed: int, prefill: list[Path], out: Path) -> dict[str, Any]:
    """`vlnav learner serve`'s settings in online DAgger (beside the run, profile and starting checkpoint):
    the BC seed, the aggregate so far as its prefill, --epochs uses of each streamed sample (offline BC's
    epochs), an update every --publish-every steps, training from the first streamed sample (the
    buffer holds the aggregate already), the final policy saved to ``out``."""
    return {
        "seed": seed,
        "prefill": tuple(prefill),
        "steps_per_sample": float(cfg.epochs),
        "publish_every_steps": cfg.dagger_publish_every,
        "min_samples": 1,
        "prompt_style": "spatial",
        "out": out,
    }


MAX_LEARNER_RESTARTS = 3
"""Restarts of a dead learner within one iteration before the stage gives up."""


class OnlineLearner:
    """The learner of one online DAgger iteration, as a supervisor of Pipeline.record_stage: restarts it when
    it dies (``tick``, every turn of the stage's loop), and at the end of the episodes waits until it has
    joined every labelled step and spent its training budget, then stops it, which publishes and saves its
    final policy (``finish``)."""

    SETTLE_S = 10.0
    """With fewer rows joined than labelled (a restarted learner): how long its count must stand still."""

    def __init__(self, pipe: Pipeline, timeout_s: float = 300.0) -> None:
        self.pipe = pipe
        self.timeout_s = timeout_s
        self.restarts = 0
        self.exit_codes: list[int] = []
        self.stopping = False
        self.last_stats: dict[str, Any] = {}

    def bind(self, run: str, svc: description.Service) -> None:
        """The iteration's run and learner service, once the stage is described (before it starts)."""
        self.run, self.svc = run, svc
        self.names = {svc.name}

    def tick(self) -> None:
        """Start the learner again if it died (it starts from the same checkpoint and prefill)."""
        child = self.pipe.launcher.children.get(self.svc.name)
        if self.stopping or (child is not None and child.alive()):
            return
        code = self.pipe.launcher.stop([self.svc.name]).get(self.svc.name)  # reaps the dead one
        self.exit_codes.append(code if code is not None else -1)
        if self.restarts >= MAX_LEARNER_RESTARTS:
            raise PipelineError(f"{self.svc.name} died {self.restarts + 1} times; see {self.pipe.out / 'logs'}")
        self.restarts += 1
        log.warning("%s exited (status %s): restarting it (%d)", self.svc.name, code, self.restarts)
        self.pipe.launcher.start_service(self.svc)

    def stats(self) -> dict[str, Any] | None:
        """The live learner's counters (its presence info), None when it does not answer."""
        session: Any = self.pipe.session  # the hub session (typed object where it is opened)
        for info in bus.query_info(session, self.run):
            if info.get("service") == "learner" and info.get("id") == self.svc.config.ident:
                stats = info.get("stats")
                return stats if isinstance(stats, dict) else None
        return None

    def finish(self, labelled_steps: int) -> None:
        """Wait for the learner to catch up (every labelled step joined, or a restarted learner's count
        standing still, no half pending, its budget spent), then stop it: it publishes and saves its final
        policy and waits for the recorder to confirm it."""
        deadline = time.monotonic() + self.timeout_s
        seen, since = -1, time.monotonic()
        while True:
            self.tick()
            st = self.stats()
            if st is not None:
                self.last_stats = st
                rows, pending = int(st.get("rows_received", 0)), int(st.get("pending", 0))
                budget = st.get("steps_budget")
                if rows != seen:
                    seen, since = rows, time.monotonic()
                trained = budget is None or int(st.get("steps", 0)) >= int(budget)
                settled = time.monotonic() - since > (self.SETTLE_S if self.restarts else 3 * self.SETTLE_S)
                if pending == 0 and trained and (rows >= labelled_steps or settled):
                    break
            if time.monotonic() > deadline or self.pipe.stop.is_set():
                raise PipelineError(
                    f"{self.svc.name} did not catch up with the iteration's {labelled_steps} labelled steps "
                    f"in {self.timeout_s:.0f} s (last counters: {self.last_stats}); see {self.pipe.out / 'logs'}"
                )
            time.sleep(0.5)
        self.stopping = True
        code = self.pipe.launcher.stop([self.svc.name], timeout_s=60)[self.svc.name]
        if code != 0:
            raise PipelineError(f"{self.svc.name} exited with status {code} when stopped; see {self.pipe.out / 'logs'}")

    def summary(self, labelled_steps: int) -> dict[str, Any]:
        """What the learner did in the iteration, from its final checkpoint and last counters."""
        out = Path(self.svc.config.out)
        final = json.loads((out / "config.json").read_text())
        data = final.get("training_data", {})
        return {
            "labelled_steps": labelled_steps,
            "rows_received": data.get("rows_received"),
            "prefilled_rows": data.get("prefilled_rows"),
            "steps": data.get("steps"),
            "policy_version": final.get("policy_version"),
            "learner_instance": final.get("extra", {}).get("learner_instance"),
            "restarts": self.restarts,
            "exit_codes": self.exit_codes,
            "join": self.last_stats.get("join"),
            "repeatable": False,
        }
