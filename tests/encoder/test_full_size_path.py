"""The full-size path at real size, as real processes on a loopback peer mesh: a `vlnav encoder --model
so400m-random --deterministic` (the So400M/14-384 architecture, all 27 layers, random weights) answers real
256x256 frames with 1152-dim embeddings, a `vlnav student` at 1152 dims answers those, and the image and text
kinds come from `so400m-random-L1` replicas (the same widths, input and embedding with one layer per tower).

Cost: about 2-3 CPU minutes and 5.5 GB of memory (the full-size encoder 3.8 GB), nearly all of it the
full-size encoder's start: building 878 M weights (about 50 s), then its deterministic probe and check, nine
image calls of about 7 s. Measured 10.7 minutes wall at a load average of 12-15 on the shared 2-core VM, where
that encoder got a sixth of a core (start 611 s, the tests 22 s); marked slow.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from vlnav_testing import obs_batch, tiny_checkpoint

from vlnav.common import bus, keys
from vlnav.common.messages import ActBatch, EmbBatch, ObsBatch, decode
from vlnav.services import status as status_mod
from vlnav.services.bench.encoder import spawn_encoder
from vlnav.services.bench.pipeline import sample_frames
from vlnav.services.bench.procs import spawn_vlnav
from vlnav.services.bench.procs import stop_child as stop_process
from vlnav.services.encoder.sources import FULL_SIZE_CALL_ROWS

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

RUN = "fullsize"
DIM = 1152
FULL = "enc-full"
KINDS = {"image": "enc-image", "text": "enc-text"}
START_S = 900.0
"""The full-size encoder's start on a loaded 2-core box (about 2 minutes quiet)."""


def _obs(run: str, worker: str, seq: int, frames: np.ndarray, instructions: list[str]) -> ObsBatch:
    ids = np.arange(len(frames), dtype=np.int64)
    return obs_batch(
        worker, seq, ids, run=run, driver="student", episodes=ids + 100, instructions=instructions, images=frames
    )


@pytest.fixture(scope="module")
def mesh(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    logs = tmp_path_factory.mktemp("full-size-logs")
    ckpt = tiny_checkpoint(logs / "student-ckpt", model="so400m-random", dim=DIM, hidden=(64, 64))
    hub = bus.free_tcp_endpoint()
    common = {"device": "cpu", "threads": 1, "deterministic": True, "max_wait_ms": 5}
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        procs = {
            # graph eager: the trace and its check would add about 80 s of image calls to the start.
            FULL: spawn_encoder(RUN, FULL, hub, logs / "full.log", model="so400m-random", graph="eager", **common),
            **{
                ident: spawn_encoder(
                    f"{RUN}-{kind}",
                    ident,
                    hub,
                    logs / f"{kind}.log",
                    model="so400m-random-L1",
                    embedding_kind=kind,
                    **common,
                )
                for kind, ident in KINDS.items()
            },
        }
        log_file = open(logs / "student.log", "wb")  # noqa: SIM115 - closed below
        procs["student"] = spawn_vlnav(
            hub, "student", "--run", RUN, "--checkpoint", str(ckpt), stdout=log_file, stderr=log_file
        )
        started = time.monotonic()
        try:
            for run, service, ident in [
                (RUN, "encoder", FULL),
                (RUN, "student", None),
                *[(f"{RUN}-{k}", "encoder", i) for k, i in KINDS.items()],
            ]:
                with bus.LivenessWatch(session, run, service) as watch:
                    left = START_S - (time.monotonic() - started)
                    if not watch.wait_for(lambda ids, i=ident: (i in ids) if i else bool(ids), max(left, 1.0)):
                        tails = "\n".join(f"--- {p}:\n{p.read_text()[-1500:]}" for p in sorted(logs.glob("*.log")))
                        pytest.fail(f"{service} {ident or ''} of {run} did not come up:\n{tails}")
            yield {"session": session, "start_s": time.monotonic() - started}
        finally:
            for proc in procs.values():
                stop_process(proc)
            log_file.close()


def _answers(session: Any, run: str, sent: list[ObsBatch], encoder: str, student: bool = False) -> dict:
    """Publish ``sent`` to ``encoder``; collect its EmbBatch per seq (and the student's ActBatch per seq)."""
    worker = sent[0].worker
    got: dict[str, dict[int, Any]] = {"emb": {}, "act": {}}
    with (
        bus.Inbox(session, keys.emb(run, worker)) as embs,
        bus.Inbox(session, keys.act(run, "student", worker)) as acts,
    ):
        pub = bus.declare_publisher(session, keys.obs(run, worker, encoder))
        for obs in sent:
            pub.put(obs.encode())
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and (
            len(got["emb"]) < len(sent) or (student and len(got["act"]) < len(sent))
        ):
            for box, kind, cls in ((embs, "emb", EmbBatch), (acts, "act", ActBatch)):
                r = box.get(timeout=0.2)
                if r is not None:
                    msg = decode(r.payload, expect=cls)
                    got[kind][msg.seq] = msg
        pub.undeclare()
    assert sorted(got["emb"]) == [o.seq for o in sent], "encoder answers missing"
    return got


def test_full_size_encoder_and_student_answer_real_frames(mesh: dict) -> None:
    frames = sample_frames("paper", 2)[0]
    assert frames.shape == (2, 256, 256, 3)
    texts = [
        "the target is the red ball which is to your left.",
        "the target is the blue ball which is straight ahead.",
    ]
    sent = [_obs(RUN, "w0", 0, frames, texts), _obs(RUN, "w0", 1, frames[1:], texts[1:])]
    got = _answers(mesh["session"], RUN, sent, FULL, student=True)
    both, alone = got["emb"][0], got["emb"][1]
    assert (both.model, both.kind, both.encoder, both.emb.shape, both.emb.dtype) == (
        "so400m-random",
        "joint",
        FULL,
        (2, DIM),
        np.float32,
    )
    np.testing.assert_allclose(np.linalg.norm(both.emb, axis=1), 1.0, atol=1e-5)
    # The deterministic mode: a row's bits do not depend on the rows that came with it.
    np.testing.assert_array_equal(alone.emb[0], both.emb[1])
    for seq, obs in enumerate(sent):
        act = got["act"][seq]
        np.testing.assert_array_equal(act.env_ids, obs.env_ids)
        assert act.actions.shape == (len(obs.env_ids), 2) and np.isfinite(act.actions).all()
    np.testing.assert_array_equal(got["act"][1].actions[0], got["act"][0].actions[1])
    rows = status_mod.collect(mesh["session"], RUN, 5.0)
    (stats,) = [r["stats"] for r in rows if r["service"] == "encoder" and "stats" in r]
    assert (stats["dim"], stats["call_rows"], stats["encoded_images"]) == (DIM, FULL_SIZE_CALL_ROWS, 3)
    print(f"full-size encoder and student up in {mesh['start_s']:.0f} s")


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_image_and_text_kinds_at_1152_dims(mesh: dict, kind: str) -> None:
    frames = sample_frames("paper", 2)[0]
    same = ["the target is the red ball which is to your left."] * 2
    run = f"{RUN}-{kind}"
    emb = _answers(mesh["session"], run, [_obs(run, "w1", 0, frames, same)], KINDS[kind])["emb"][0]
    assert (emb.model, emb.kind, emb.emb.shape) == ("so400m-random-L1", kind, (2, DIM))
    np.testing.assert_allclose(np.linalg.norm(emb.emb, axis=1), 1.0, atol=1e-5)
    # One instruction, two frames: the text kind gives one embedding, the image kind two.
    assert np.array_equal(emb.emb[0], emb.emb[1]) == (kind == "text")
