"""Progress of long jobs: plain lines (stage, done/total, rate, time left) when output is not a terminal, at the
interval asked for; a bar on a terminal; library warnings hidden unless asked for. The real runs are `vlnav
learner train` and `vlnav expert train` with their output in a pipe, the way a redirected `make pipeline` runs
them (their TensorBoard curves are checked on the same runs)."""

from __future__ import annotations

import io
import re
import time
import warnings

import numpy as np
from vlnav_testing import SCRIPTED_EVAL, vlnav

from vlnav.common.progress import ProgressBoard, progress_line, quiet_library_warnings, track

LINE = re.compile(
    r"^progress (?P<stage>[^:]+): (?P<done>\d+)/(?P<total>\d+) steps \((?P<pct>\d+) %\)"
    r"(, (?P<rate>[\d.]+) steps/s, (?P<left>[\d.]+ s|\d+ min \d+ s) left)?"
)
DONE = re.compile(r"^progress (?P<stage>[^:]+): done, (?P<done>\d+)/(?P<total>\d+) steps in ")


def _scalars(log_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def test_a_piped_bc_training_prints_progress_lines_and_logs_tensorboard(tmp_path):
    from vlnav.services.bench.learner import synthetic

    X, Y, episodes = synthetic(6000, 16, seed=1, steps_per_episode=50)
    np.savez(tmp_path / "d.npz", emb=X, actions=Y, episodes=episodes, model=np.array("tiny-siglip"))
    proc = vlnav(
        "learner",
        "train",
        "--data",
        str(tmp_path / "d.npz"),
        "--out",
        str(tmp_path / "ck"),
        "--epochs",
        "6",
        "--batch-size",
        "32",
        "--tensorboard",
        str(tmp_path / "tb"),
        env={"VLNAV_PROGRESS_INTERVAL_S": "0.05"},
    )
    lines = [line for line in proc.stderr.splitlines() if line.startswith("progress ")]
    running = [m for m in map(LINE.match, lines) if m]
    done = [m for m in map(DONE.match, lines) if m]
    total = 6 * -(-int(0.9 * 6000) // 32)  # 6 epochs of the training split (12 of 120 episodes held out)
    assert len(running) >= 3, proc.stderr
    assert all(m["stage"] == "bc training" and int(m["total"]) == total for m in running)
    counts = [int(m["done"]) for m in running]
    assert counts == sorted(counts) and counts[0] == 0 and any(m["rate"] and m["left"] for m in running)
    assert len(done) == 1 and int(done[0]["done"]) == total and lines[-1].startswith("progress bc training: done")
    assert "loss" in lines[-1] and "epoch 6" in lines[-1]
    # The curves of the same run, as TensorBoard reads them.
    epochs = _scalars(tmp_path / "tb", "bc/train_loss")
    assert [s for s, _ in epochs] == [1, 2, 3, 4, 5, 6] and epochs[-1][1] < epochs[0][1]
    assert len(_scalars(tmp_path / "tb", "bc/val_loss")) == 6
    assert len(_scalars(tmp_path / "tb", "bc/batch_loss")) == total


def test_a_piped_ppo_training_prints_progress_lines_and_logs_tensorboard(tmp_path):
    proc = vlnav(
        "expert",
        "train",
        "--timesteps",
        "2048",
        "--num-envs",
        "4",
        "--n-steps",
        "128",
        "--n-epochs",
        "1",
        "--out",
        str(tmp_path / "ppo.zip"),
        "--tensorboard",
        str(tmp_path / "tb"),
        env={"VLNAV_PROGRESS_INTERVAL_S": "0"},
        timeout=300,
    )
    lines = [line for line in proc.stderr.splitlines() if line.startswith("progress PPO paper: ")]
    assert len(lines) >= 3 and "done, 2048/2048 steps" in lines[-1], proc.stderr
    assert any("success" in line and "left" in line for line in lines[1:-1])
    (run_dir,) = (tmp_path / "tb").iterdir()
    rows = _scalars(run_dir, "task/success_rate")
    assert rows and all(0.0 <= v <= 1.0 for _, v in rows)


def test_plain_lines_follow_the_interval_and_name_a_stopped_stage():
    out = io.StringIO()
    board = ProgressBoard(stream=out, interval_s=3600)
    assert board.mode == "lines"  # a StringIO is no terminal
    try:
        with board, board.stage("demos: expert episodes", total=40, unit="episodes") as st:
            for k in range(1, 30):
                st.update(k, note=f"{k}/{k} succeeded")
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    lines = out.getvalue().splitlines()
    # Only the first line and the last: the interval (an hour) never passed.
    assert len(lines) == 2 and lines[0].startswith("progress demos: expert episodes: 0/40 episodes (0 %)")
    assert lines[1].startswith("progress demos: expert episodes: stopped at 29/40 episodes (72 %)")
    assert lines[1].endswith("29/29 succeeded") and "demos: expert episodes" in board.times


def test_a_terminal_gets_a_bar_and_no_plain_lines():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    with track("encode", total=5, unit="batches", stream=out, mode="auto") as st:
        for _ in range(5):
            st.advance(1)
    assert "progress encode" not in out.getvalue() and "5/5" in out.getvalue()


def test_a_bars_finished_stages_show_the_time_they_took():
    out = io.StringIO()  # no terminal: rich writes the board's last frame only, once, when it closes
    with ProgressBoard(mode="bar", stream=out) as board:
        with board.stage("start services"):
            time.sleep(1.1)
        with board.stage("episodes", total=2, unit="episodes") as st:
            st.update(2)
    frame = dict(line.split(maxsplit=1) for line in out.getvalue().replace("start services", "start").splitlines())
    # Rich's time-left column showed 0:00:00 for every finished stage; each shows its own time now.
    assert frame["start"].rstrip().endswith(f"{board.times['start services']:.1f} s"), frame
    assert board.times["start services"] >= 1.1 and frame["episodes"].rstrip().endswith("0.0 s"), frame
    assert "0:00:00" not in out.getvalue()


def test_a_reused_stage_keeps_the_time_it_took_then():
    out = io.StringIO()
    board = ProgressBoard(stream=out)
    then = {"demos: start services": 8.1, "demos: expert episodes": 10.4}
    board.reused("demos", then, "2026-12-24 06:19:40", 3, 3, "episodes", "3/3 succeeded")
    board.reused("train", {})  # a ledger of before the times were kept
    # Timed as it was reused, it was "done, 3/3 episodes in 0.0 s (14932 episodes/s)".
    assert out.getvalue().splitlines() == [
        "progress demos: reused, 3/3 episodes, 3/3 succeeded; took 18 s on 2026-12-24 06:19:40",
        "progress train: reused, its time unrecorded",
    ]
    assert board.times == then


def test_line_format_without_a_total():
    assert (
        progress_line("reencode x", 120, None, "obs batches", 60.0)
        == "progress reencode x: 120 obs batches, 2.0 obs batches/s"
    )
    assert (
        progress_line("a", 3, 10, "", 1.0, fields={"loss": 0.123456})
        == "progress a: 3/10 (30 %), 3.0 /s, 2.3 s left, loss 0.1235"
    )


def test_library_warnings_are_quiet_unless_verbose():
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        quiet_library_warnings(verbose=False)
        warnings.warn_explicit("old API", DeprecationWarning, "lib.py", 1, module="transformers.utils")
        warnings.warn_explicit("vlnav's own", UserWarning, "x.py", 1, module="vlnav.services.learner.train")
        assert [str(w.message) for w in seen] == ["vlnav's own"]
        quiet_library_warnings(verbose=True)
        warnings.warn_explicit("old API", DeprecationWarning, "lib.py", 2, module="transformers.utils")
        assert [str(w.message) for w in seen][-1] == "old API"


def test_the_launcher_relays_a_jobs_progress_lines(tmp_path):
    from vlnav.services.bench.learner import synthetic
    from vlnav.services.learner import OfflineConfig
    from vlnav.services.stack.description import Service
    from vlnav.services.stack.launcher import Launcher

    X, Y, episodes = synthetic(4000, 16, seed=3, steps_per_episode=40)
    np.savez(tmp_path / "d.npz", emb=X, actions=Y, episodes=episodes, model=np.array("tiny-siglip"))
    job = Service("train", OfflineConfig(data=(tmp_path / "d.npz",), out=tmp_path / "ck", epochs=8, batch_size=16))
    seen: list[str] = []
    with Launcher(tmp_path / "logs", hub="tcp/127.0.0.1:9", env={"VLNAV_PROGRESS_INTERVAL_S": "0.1"}) as launcher:
        launcher.run_job(job, 300, progress=seen.append)
    assert seen and all(line.startswith("bc training: ") for line in seen)
    assert len(set(seen)) == len(seen)  # each new line once
    log = (tmp_path / "logs" / "train.log").read_text()
    assert seen[-1] in log and "progress bc training: done" in log


def test_a_piped_evaluation_prints_its_episodes_as_they_end(tmp_path):
    proc = vlnav(
        *SCRIPTED_EVAL,
        "--episodes",
        "3",
        "--workers",
        "1",
        "--envs",
        "3",
        "--run",
        "progress-eval",
        "--out",
        str(tmp_path / "eval"),
        env={"VLNAV_PROGRESS_INTERVAL_S": "0"},
        timeout=300,
    )
    lines = [line for line in proc.stderr.splitlines() if line.startswith("progress evaluate expert: ")]
    assert lines[0].startswith("progress evaluate expert: 0/3 episodes (0 %)"), proc.stderr
    assert lines[-1].startswith("progress evaluate expert: done, 3/3 episodes in ")
    assert lines[-1].endswith("3/3 succeeded") and "success 100.0 %" in proc.stdout
