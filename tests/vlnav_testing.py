"""What every test area shares, as a pytest plugin (tests/conftest.py loads it with ``pytest_plugins``): running
`vlnav` commands as real processes (``vlnav``, ``Service``), the fixtures ``endpoint`` (a free loopback
endpoint) and ``start_service`` (a `vlnav` service stopped at teardown), a run of real sims and their scripted
drivers (``scripted_actors``, ``run_sims``), command lines a command must refuse (``bad_options``,
``user_error``), and the messages of stand-in peers (``obs_batch``, ``emb_batch``, ``episode_event``; ``episode_record``
and ``episode_stream``: the evaluator's records of such episodes, ``report_meta``: a report's run facts; only what
a test varies is named at the call), the conditions a test waits on instead of a fixed sleep (``wait_for_text``
in a log, ``reached``: a subscription matched, ``received``: a count of messages in), and one small
`vlnav pipeline` run directory taken through --resume (``resumed_run``, shared by the resume and DAgger tests).

A module of its own (not conftest.py) because several test folders have a conftest.py, and a spawned child
importing "conftest" would find whichever comes first on its sys.path.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    import numpy as np

    from vlnav.common.messages import EmbBatch, EpisodeEvent, ObsBatch

VLNAV = [sys.executable, "-m", "vlnav.services"]
"""The `vlnav` command, run by the interpreter running the tests."""

SCRIPTED_EVAL = ("evaluate", "--driver", "expert", "--expert-policy", "scripted")
"""`vlnav evaluate` of the scripted expert: an evaluation with no model or checkpoint to load."""


def bad_options(*cases: tuple[list[str], str]) -> pytest.MarkDecorator:
    """Parametrize a test by ``args``, options a command must refuse, and ``message``, what its one error line
    must say (checked with :func:`user_error`)."""
    return pytest.mark.parametrize("args, message", cases)


def user_error(app: Any, argv: Sequence[str]) -> str:
    """What `app` prints for ``argv``, a command line it must refuse as a UserError: common/errors.py's policy
    for every command is exit 2 and one line, no traceback."""
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, list(argv))
    assert result.exit_code == 2, result.output
    assert result.output.count("\n") == 1 and "Traceback" not in result.output, result.output
    return result.output


def vlnav(*args: str, timeout: float = 120, check: bool = True, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run one `vlnav` command to completion and return its output."""
    proc = subprocess.run(
        [*VLNAV, *args], capture_output=True, text=True, timeout=timeout, env={**os.environ, **(env or {})}
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"vlnav {' '.join(args)} exited {proc.returncode}\n{proc.stdout}\n{proc.stderr}")
    return proc


class Service:
    """A `vlnav` service started in the background; stopped with SIGTERM (then SIGKILL) at teardown."""

    def __init__(self, *args: str, log_dir: Path, env: dict | None = None) -> None:
        self.args = args
        self.log_path = log_dir / f"{args[0]}-{time.monotonic_ns()}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [*VLNAV, *args], stdout=self._log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}
        )

    def stop(self, timeout: float = 5.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()


def wait_for_text(path: Path, *texts: str, timeout_s: float = 60.0) -> str:
    """The text of the file ``path`` (a child's log) once it holds any of ``texts``: the condition a fixed sleep
    would guess at; fails with the file's tail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        text = path.read_text(errors="replace") if path.is_file() else ""
        if any(t in text for t in texts):
            return text
        assert time.monotonic() < deadline, f"{path} has none of {texts} after {timeout_s} s:\n{text[-2000:]}"
        time.sleep(0.05)


def reached(session: Any, *keys: str, timeout_s: float = 20.0) -> list[Any]:
    """Publishers of ``session`` on ``keys``, returned once each has a matching subscriber: a subscription
    declared in another session has reached this one (what a fixed sleep before the first put guessed at)."""
    from vlnav.common import bus
    from vlnav.services.bench.procs import wait_matched

    publishers = [bus.declare_publisher(session, key) for key in keys]
    assert wait_matched(publishers, timeout_s), f"no subscriber on {keys} reached this session in {timeout_s} s"
    return publishers


def received(inbox: Any, count: int, timeout_s: float = 10.0) -> list[Any]:
    """What ``inbox`` (a ``bus.Inbox``) holds once ``count`` items have come (or ``timeout_s`` passed), and
    whatever else is already there: what a finished run published may still be on its way, and its count
    says when it is all in, where a fixed sleep guessed. Fewer on a timeout: the test's assertions say what."""
    items: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while len(items) < count and (left := deadline - time.monotonic()) > 0:
        item = inbox.get(timeout=min(left, 0.5))
        if item is not None:
            items.append(item)
    items.extend(iter(inbox.get_nowait, None))
    return items


def obs_batch(
    worker: str,
    seq: int,
    ids: Any,
    *,
    images: np.ndarray | None = None,
    instructions: Sequence[str] | None = None,
    run: str = "r",
    driver: str = "expert",
    episodes: np.ndarray | None = None,
    episode_steps: np.ndarray | None = None,
    state: np.ndarray | None = None,
) -> ObsBatch:
    """A stand-in sim's batch of rows ``ids``: ``episodes`` default to the env ids, ``episode_steps`` to ``seq``,
    targets to id mod 5, the state to zeros and every instruction to the red ball's."""
    import numpy as np

    from vlnav.common.messages import ObsBatch

    env_ids = np.asarray(ids, np.int64)
    n = len(env_ids)
    return ObsBatch(
        run=run,
        worker=worker,
        seq=seq,
        driver=driver,
        profile="paper",
        env_ids=env_ids,
        episodes=env_ids if episodes is None else episodes,
        episode_steps=np.full(n, seq, np.int64) if episode_steps is None else episode_steps,
        targets=env_ids % 5,
        state=np.zeros((n, 4), np.float32) if state is None else state,
        instructions=list(instructions) if instructions is not None else ["go to the red ball"] * n,
        images=images,
    )


def emb_batch(
    worker: str,
    seq: int,
    ids: Any,
    emb: np.ndarray,
    *,
    run: str = "r",
    episodes: np.ndarray | None = None,
    episode_steps: np.ndarray | None = None,
    encoder: str = "e0",
    model: str = "m",
    kind: str = "joint",
    t_obs_ns: int = 0,
) -> EmbBatch:
    """A stand-in encoder's batch: rows ``ids`` embedded as ``emb``; ``episodes`` default to the env ids and
    ``episode_steps`` to ``seq`` (one step per batch since each episode began with the stream)."""
    import numpy as np

    from vlnav.common.messages import EmbBatch

    env_ids = np.asarray(ids, np.int64)
    return EmbBatch(
        run=run,
        worker=worker,
        seq=seq,
        encoder=encoder,
        model=model,
        kind=kind,
        env_ids=env_ids,
        episodes=env_ids if episodes is None else episodes,
        episode_steps=np.full(len(env_ids), seq) if episode_steps is None else episode_steps,
        emb=emb,
        t_obs_ns=t_obs_ns,
    )


def episode_event(
    run: str,
    worker: str,
    episode: int,
    *,
    event: str = "end",
    outcome: str | None = "success",
    target: int = 0,
    profile: str = "paper",
    **fields: Any,
) -> EpisodeEvent:
    """An episode's start or end event (``outcome`` only on an end) of target sphere ``target`` of
    ``profile``, started at the origin by the expert; ``fields`` set any other field of EpisodeEvent."""
    from vlnav.common import task
    from vlnav.common.messages import EpisodeEvent

    values: dict[str, Any] = {"seed": 0, "env_id": 0, "start_pose": [0.0, 0.0, 0.0], "driver": "expert", **fields}
    return EpisodeEvent(
        run=run,
        worker=worker,
        event=event,
        episode=episode,
        target=target,
        target_name=task.get_profile(profile).sphere_names[target],
        profile=profile,
        outcome=outcome if event == "end" else None,
        **values,
    )


def episode_record(
    episode: int,
    outcome: str = "success",
    steps: int = 100,
    ret: float = -5.0,
    seed: int = 7,
    target: int = 0,
    path: float = 2.0,
    straight: float = 1.0,
    worker: str = "w0",
) -> dict[str, Any]:
    """One episode's record as the evaluator keeps it (an end event of run "r"): the metrics' and reports' input."""
    return episode_event(
        "r",
        worker,
        episode,
        outcome=outcome,
        target=target,
        seed=seed,
        env_id=episode % 3,
        start_pose=[0.1, 0.2, 0.3],
        steps=steps,
        ret=ret,
        path_length=path,
        straight_line=straight,
        final_distance=0.0 if outcome == "success" else 1.5,
    ).to_record()


def episode_stream() -> list[dict[str, Any]]:
    """20 episodes: 15 successes with steps 100..114, then 3 timeouts, 1 out of bounds, 1 wrong sphere."""
    recs = [episode_record(i, steps=100 + i, ret=float(i), target=i % 3) for i in range(15)]
    recs += [episode_record(15 + i, "timeout", steps=1000, ret=-50.0) for i in range(3)]
    recs += [
        episode_record(18, "out_of_bounds", steps=40, ret=-20.0),
        episode_record(19, "wrong_sphere", steps=60, ret=-30.0),
    ]
    return recs


def report_meta(**kw: Any) -> dict[str, Any]:
    """The run facts a report is written with (a tiny-encoder run of the paper profile); ``kw`` replaces any."""
    base = dict(
        model="tiny-siglip",
        is_tiny=True,
        profile="paper",
        prompt_style="spatial",
        seed=3,
        train_episodes=10,
        eval_episodes=20,
        vlnav_version="0.1.0",
        date="2025-01-01",
        machine="test",
    )
    return {**base, **kw}


@contextlib.contextmanager
def scripted_actors(
    session: Any, hub: str, run: str, log_dir: Path, actors: dict[str, Sequence[str]]
) -> Iterator[list[subprocess.Popen]]:
    """`vlnav scripted-actor --actor NAME ARGS` for each entry of ``actors`` on the peer mesh of ``hub``, each
    live in ``run`` before the next starts (logs: ``log_dir/NAME.log``); terminated when the block ends."""
    from vlnav.services.bench.procs import wait_alive
    from vlnav.services.stack.launcher import peer_args

    procs: list[subprocess.Popen] = []
    try:
        for actor, args in actors.items():
            log = log_dir / f"{actor}.log"
            cmd = [*VLNAV, "scripted-actor", "--run", run, "--actor", actor, *args, *peer_args(hub)]
            procs.append(subprocess.Popen(cmd, stderr=open(log, "wb")))
            assert wait_alive(session, run, actor, timeout_s=60), log.read_text()
        yield procs
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(30)


def run_sims(hub: str, run: str, log_dir: Path, workers: Sequence[Sequence[str]], *args: str, timeout: float) -> None:
    """One `vlnav sim` of ``run`` per entry of ``workers`` on the peer mesh of ``hub``, all at once, each with its
    own options and then ``args``; each must exit 0 within ``timeout`` s (logs: ``log_dir/sim<index>.log``)."""
    from vlnav.services.stack.launcher import peer_args

    time.sleep(0.5)  # a subscription that has reached this peer (a recorder's) takes a moment to reach the sims' too
    logs = [log_dir / f"sim{index}.log" for index in range(len(workers))]
    sims = [
        subprocess.Popen(
            [*VLNAV, "sim", "--run", run, "--worker-index", str(index), "--num-workers", str(len(workers)), *own]
            + [*args, *peer_args(hub)],
            stderr=open(log, "wb"),
        )
        for index, (own, log) in enumerate(zip(workers, logs, strict=True))
    ]
    for sim, log in zip(sims, logs, strict=True):
        assert sim.wait(timeout=timeout) == 0, log.read_text()[-3000:]


@pytest.fixture
def endpoint() -> str:
    from vlnav.common.bus import free_tcp_endpoint

    return free_tcp_endpoint()


@pytest.fixture
def start_service(tmp_path: Path) -> Iterator:
    """``start_service("router", "--listen", ep)`` runs a `vlnav` service; every one is stopped at teardown."""
    started: list[Service] = []

    def start(*args: str, env: dict | None = None) -> Service:
        svc = Service(*args, log_dir=tmp_path, env=env)
        started.append(svc)
        return svc

    yield start
    for svc in started:
        svc.stop()


TINY_SIGLIP_DIM = 64
"""Embedding size of tiny-siglip."""


def tiny_checkpoint(
    path: Path,
    full_speed: bool = False,
    *,
    model: str = "tiny-siglip",
    dim: int = TINY_SIGLIP_DIM,
    hidden: tuple[int, ...] = (16, 16),
) -> Path:
    """A BC checkpoint for ``model``'s joint embeddings (tiny-siglip's by default) with seeded random weights;
    ``full_speed``: both wheels forward whatever it sees (short episodes: it leaves the arena)."""
    import numpy as np
    import torch

    from vlnav.services.learner import BCPolicy, save_checkpoint

    torch.manual_seed(0)
    policy = BCPolicy(dim, hidden)
    policy.fit_standardizer(np.random.default_rng(0).normal(size=(64, dim)).astype(np.float32))
    if full_speed:
        with torch.no_grad():
            last = policy.net[-2]
            last.weight.zero_()
            last.bias.fill_(3.0)
    meta = {
        "model": model,
        "embedding_kind": "joint",
        "profile": "paper",
        "prompt_style": "spatial",
        "training_data": {},
        "policy_version": 0,
        "vlnav_version": "test",
    }
    save_checkpoint(path, policy, meta)
    return path


LAYOUT = Path(__file__).parents[1] / "foxglove" / "layout.json"


def layout_topics(worker: str = "sim0") -> set[str]:
    """Every topic a panel of foxglove/layout.json names (message paths cut to their topic), with the layout's
    worker id ``sim0`` replaced by ``worker``."""
    import json

    layout = json.loads(LAYOUT.read_text())
    named = set()
    for cfg in layout["configById"].values():
        for path in [
            cfg.get("topicPath"),
            cfg.get("topicToRender"),
            cfg.get("imageMode", {}).get("imageTopic"),
            cfg.get("imageMode", {}).get("calibrationTopic"),
            *[p["value"] for p in cfg.get("paths", [])],
            *cfg.get("topics", {}),
        ]:
            if path:
                named.add(path.split(".")[0].replace("/sim0/", f"/{worker}/"))
    return named


def record_demos(
    out_dir: Path,
    *,
    run: str = "demo",
    profile: str = "paper",
    episodes: int = 4,
    envs: int = 2,
    max_steps: int = 40,
    image_px: int = 32,
    embedding_kind: str = "joint",
    model: str = "tiny-siglip",
    seed: int = 0,
    state_rule: bool = True,
    **task_overrides,
) -> Path:
    """A recording of ``episodes`` pursuit-expert episodes (MuJoCo pixels, tiny-siglip embeddings by default),
    of the kind the pipeline's demonstrations are, as the recorder writes one: obs (with images), emb,
    act and episode events of one sim worker; returns its path. ``state_rule``: the episode events state the
    instruction rule, as the sim worker's do (off: as in recordings made before they did)."""
    import numpy as np

    from vlnav.common import keys
    from vlnav.common import task as task_mod
    from vlnav.common.env import VecEnv
    from vlnav.common.messages import ActBatch, EmbBatch, EpisodeEvent, ObsBatch
    from vlnav.common.pursuit import PursuitExpert
    from vlnav.services.encoder import load_encoder
    from vlnav.services.recorder import RecorderConfig, Recording

    task = task_mod.get_profile(profile, image_size_px=image_px, max_steps=max_steps, **task_overrides)
    rule = task.instruction_update if state_rule else None
    encoder = load_encoder(model, embedding_kind=embedding_kind)
    expert = PursuitExpert(task)
    worker = "sim0"
    episode_of = np.full(envs, -1, dtype=np.int64)
    next_episode = 0
    with VecEnv(task, envs, "pixels") as env, Recording(RecorderConfig(run=run, out_dir=str(out_dir))) as rec:

        def put(key: str, msg) -> None:
            rec.write(key, msg.encode(), time.time_ns())

        def start(i: int) -> None:
            nonlocal next_episode
            env.reset(i, seed, next_episode)
            episode_of[i] = next_episode
            next_episode += 1
            put(
                keys.episode(run, worker),
                EpisodeEvent.from_summary(run, worker, "start", env.episode_summary(i), "expert", profile, rule),
            )

        for i in range(min(envs, episodes)):
            start(i)
        seq = 0
        while (live := np.flatnonzero(episode_of >= 0)).size:
            o = env.observe(live)
            obs = ObsBatch.from_observation(o, run, worker, seq, "expert", profile, episode_of[live].copy())
            put(keys.obs(run, worker, "enc0"), obs)
            emb = encoder.encode(o.images, o.instructions)
            put(keys.emb(run, worker), EmbBatch.answering(obs, emb, encoder="enc0", model=model, kind=embedding_kind))
            actions = expert.act(o.state)
            put(keys.act(run, "expert", worker), ActBatch.answering(obs, "expert", actions))
            result = env.step(actions, live)
            for row, i in enumerate(live):
                if result.done[row]:
                    put(
                        keys.episode(run, worker),
                        EpisodeEvent.from_summary(
                            run, worker, "end", env.episode_summary(int(i)), "expert", profile, rule
                        ),
                    )
                    episode_of[i] = -1
                    if next_episode < episodes:
                        start(int(i))
            seq += 1
    return Path(rec.files[0])


STEP_LIMIT = ("--max-episode-steps", "250")
"""The suite's episode step limit: the expert's episodes take 107-144 steps, a failing student's ran to the
paper profile's 1,000, and those evaluations were two thirds of a small pipeline's time."""


def small_pipeline(epochs: int = 2) -> tuple[str, ...]:
    """The options of the smallest `vlnav pipeline` with every stage: 3 demonstrations, 2 evaluation episodes,
    one BC seed, no controls, episodes of at most 250 steps."""
    return (
        *STEP_LIMIT,
        "--train-episodes",
        "3",
        "--eval-episodes",
        "2",
        "--epochs",
        str(epochs),
        "--bc-seeds",
        "1",
        "--no-controls",
    )


DAGGER_MEMORY = ("--dagger-iterations", "1", "--dagger-episodes", "2", "--context", "2")
"""DAgger (one iteration of two episodes) and the student with memory of the last two embeddings."""


def run_pipeline(*args: str, ok: bool = True) -> subprocess.CompletedProcess:
    """`vlnav pipeline ARGS` as a user runs it (every service a real process); it must exit 0 when ``ok``."""
    from vlnav.services.stack.launcher import vlnav_argv

    proc = subprocess.run(
        vlnav_argv("pipeline", *args),
        capture_output=True,
        text=True,
        timeout=1200,
        env={**os.environ, "MUJOCO_GL": "egl"},
    )
    if ok:
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@dataclass(frozen=True)
class ResumedRun:
    """What each step of ``resumed_run`` left, read right after it: a later step rewrites report.json,
    pipeline.json and the saved config, so each test sees the state it asserts on whatever order they run in."""

    out: Path
    """The run directory, as the last step (DAgger) left it."""
    first: dict[str, Any]
    """report.json of the first, fresh run."""
    saved: Any
    """pipeline-config.json as the first run wrote it (a PipelineConfig)."""
    refused: subprocess.CompletedProcess
    """The same command again without --resume or --overwrite."""
    again: dict[str, Any]
    """pipeline.json after --resume with the same options."""
    again_report: dict[str, Any]
    """report.json after --resume with the same options."""
    changed: dict[str, Any]
    """pipeline.json after --resume with 3 epochs instead of 2."""
    dagger: dict[str, Any]
    """pipeline.json after --resume with 3 epochs, DAgger and --context 2 (report.json is this step's)."""


@pytest.fixture(scope="session")
def resumed_run(tmp_path_factory: pytest.TempPathFactory) -> ResumedRun:
    """One small pipeline run directory taken through --resume: fresh, refused, reused, redone with another
    epoch count, then with DAgger and memory added. A fresh run is about a minute here, most of it the
    demonstration and evaluation stages; test_pipeline_resume and test_dagger_pipeline each paid for their
    own. The DAgger step runs every DAgger stage for real and reuses the BC stages the steps before finished."""
    from vlnav.common.config import load_config
    from vlnav.services.experiments.config import PipelineConfig

    # Named "run": the run name (every child's key prefix and log name) comes from the folder's name.
    out = tmp_path_factory.mktemp("resumed") / "run"
    run_pipeline(*small_pipeline(), "--out", str(out))
    first = json.loads((out / "report.json").read_text())
    saved = load_config(PipelineConfig, out / "pipeline-config.json")
    refused = run_pipeline(*small_pipeline(), "--out", str(out), ok=False)
    run_pipeline(*small_pipeline(), "--out", str(out), "--resume")
    again = json.loads((out / "pipeline.json").read_text())
    again_report = json.loads((out / "report.json").read_text())
    run_pipeline(*small_pipeline(epochs=3), "--out", str(out), "--resume")
    changed = json.loads((out / "pipeline.json").read_text())
    run_pipeline(*small_pipeline(epochs=3), *DAGGER_MEMORY, "--out", str(out), "--resume")
    dagger = json.loads((out / "pipeline.json").read_text())
    return ResumedRun(out, first, saved, refused, again, again_report, changed, dagger)


IN_TREE_BUILDS = "in-tree builds"
"""The xdist group of the tests that build in the checkout itself (a wheel, the Docker images: pip's in-tree
build directory, docker/wheels/) or drive the one Docker engine: two at once would share those."""


SLOW_LANE = "slow lane"
"""The xdist group of every module holding a `slow` test: the pipelines, fault runs, benches and ISA runs, one
after another on one worker while the other runs the Docker group and the quick tests beside them."""

SHARED_RECORDINGS = ("recorded", "sim_recorded")
"""Session fixtures (tests/recorder/conftest.py) that a worker builds once for all the tests it runs."""


@pytest.hookimpl(trylast=True)  # after -m and -k have deselected: `make test-fast` has no slow lane
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Units of work for ``pytest -n`` (``--dist loadgroup``, as ``make test`` runs it), sent out longest first
    (by the largest timeout a test in them declares).

    On 2 cores most of the suite's CPU is in about 25 tests that run whole stacks (pipelines, Docker, benches).
    Two of them at once each took 2.5-5x their time alone, and a fresh-clone run whose units went out longest
    first, so with heavy units on both workers, took 32 minutes: no faster than one worker (issue 32). So the
    modules with a `slow` test form one unit, the slow lane, which one worker runs in turn; the other worker
    takes the Docker group (``IN_TREE_BUILDS``), whose engine runs beside the lane, then the quick tests, which
    mostly wait on processes and the bus. A module stays on one worker (its module fixtures are built once);
    so do the users of the shared recordings of tests/recorder/conftest.py."""
    slow_modules = {item.module.__name__ for item in items if item.get_closest_marker("slow")}
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            uses = getattr(item, "fixturenames", ())
            shared = [name for name in SHARED_RECORDINGS if name in uses]
            if item.module.__name__ in slow_modules or "resumed_run" in uses:
                name = SLOW_LANE
            else:
                name = shared[0] if shared else item.module.__name__
            item.add_marker(pytest.mark.xdist_group(name))

    def group(item: pytest.Item) -> str:
        return str(item.get_closest_marker("xdist_group").args[0])  # type: ignore[union-attr]

    default = float(config.getini("timeout") or 0)
    weight: dict[str, float] = {}
    for item in items:
        mark = item.get_closest_marker("timeout")
        allowed = float(mark.args[0]) if mark is not None and mark.args else default
        for key in (group(item), item.module.__name__):
            weight[key] = max(weight.get(key, 0.0), allowed)
    weight[SLOW_LANE] = float("inf")  # first: the longest unit by far
    # Within a unit, its modules longest first, each module's tests together and in their own order.
    items.sort(key=lambda item: (-weight[group(item)], -weight[item.module.__name__], item.module.__name__))
