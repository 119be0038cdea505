"""Recorder under SIGKILL, damaged files, rotation, and bad settings."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from dataclasses import fields

import numpy as np
import pytest

from vlnav.common import bus, dataset

VLNAV = [sys.executable, "-m", "vlnav.services"]


def test_sigkilled_recording_still_reads(tmp_path):
    from vlnav.services.bench import recorder as bench

    hub = bus.free_tcp_endpoint()
    with bus.open_session(bus.embedded_config(hub, listen_hub=True)) as session:
        proc = bench.start_recorder(
            hub, "killed", tmp_path / "out", "--flush-interval-s", "0.2", log_file=open(tmp_path / "rec.log", "wb")
        )
        try:
            assert bench.wait_alive(session, "killed", "recorder", timeout_s=60)
            published = bench.drive(session, "killed", envs=2, steps=30, image_px=32, wait_matching_s=20)
            time.sleep(1.5)  # past a flush interval: the written chunks are closed
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
    files = sorted((tmp_path / "out").glob("*.mcap"))
    assert len(files) == 1
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    with open(files[0], "rb") as f:
        with pytest.raises(McapError):  # no footer: indexed readers give up...
            make_reader(f).get_summary()
    recs = list(dataset.iter_bus(files, ["obs"]))  # ...the dataset reader reads the complete chunks linearly
    assert len(recs) == published["counts"]["obs"] == 30
    import hashlib

    assert [hashlib.sha256(r.payload).hexdigest() for r in recs] == published["obs_sha256"]
    assert len(dataset.load(files)) == 60


def _bad_files(tmp_path, good):
    data = good.read_bytes()
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"this is not an mcap file at all" * 10)
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(data[:10])
    corrupt = tmp_path / "corrupt.mcap"
    mid = len(data) // 2
    corrupt.write_bytes(data[:mid] + bytes(b ^ 0xFF for b in data[mid : mid + 4096]) + data[mid + 4096 :])
    return garbage, tiny, corrupt


def test_bad_files_give_a_clear_error_naming_the_file(recorded, tmp_path):
    garbage, tiny, corrupt = _bad_files(tmp_path, recorded.files[0])
    for path in (garbage, tiny, corrupt, tmp_path / "missing.mcap"):
        with pytest.raises(dataset.RecordingError, match=str(path.name)):
            list(dataset.iter_bus([path]))
        proc = subprocess.run(
            [*VLNAV, "replay", str(path), "--rate", "max", "--mode", "peer", "--listen", "tcp/127.0.0.1:0"],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert proc.returncode == 2, proc.stderr
        assert path.name in proc.stderr and "Traceback" not in proc.stderr


def test_truncated_file_reads_up_to_the_cut(recorded, tmp_path):
    from vlnav.services.recorder.config import RecorderConfig
    from vlnav.services.recorder.writer import Recording

    with Recording(RecorderConfig(run="many", out_dir=str(tmp_path), chunk_size_bytes=64 * 1024)) as rec:
        for r in dataset.iter_bus(recorded.files):
            rec.write(r.key, r.payload, r.recv_ns)
    data = rec.files[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    recs = list(dataset.iter_bus([cut], ["obs"]))
    assert 0 < len(recs) < 40
    assert all(r.file == str(cut) for r in recs)


def test_files_rotate_by_episode_count_and_each_file_stands_alone(recorded, tmp_path):
    from mcap.reader import make_reader

    from vlnav.services.recorder.config import RecorderConfig
    from vlnav.services.recorder.writer import Recording

    cfg = RecorderConfig(run="rot", out_dir=str(tmp_path), max_file_episodes=4)
    with Recording(cfg) as rec:
        for r in dataset.iter_bus(recorded.files):
            rec.write(r.key, r.payload, r.recv_ns)
    assert len(rec.files) >= 3  # 8 episode ends in the recorded run
    total = 0
    for path in rec.files:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        topics = {c.topic for c in summary.channels.values()}
        n_obs = sum(
            n
            for cid, n in summary.statistics.channel_message_counts.items()
            if summary.channels[cid].topic == "/bus/obs/w0"
        )
        if n_obs:  # a file with observations shows the arena and the robots on its own
            assert {"/arena", "/env/w0/0/scene", "/env/w0/0/tf", "/env/w0/0/calibration", "/env/w0/0/camera"} <= topics
        total += n_obs
    assert total == 40
    with pytest.raises(FileExistsError, match="rot_000.mcap"):
        Recording(cfg)


def test_rotation_by_size(recorded, tmp_path):
    from vlnav.services.recorder.config import RecorderConfig
    from vlnav.services.recorder.writer import Recording

    cfg = RecorderConfig(
        run="size", out_dir=str(tmp_path), chunk_size_bytes=64 * 1024, max_file_bytes=64 * 1024, compression="none"
    )
    with Recording(cfg) as rec:
        for r in dataset.iter_bus(recorded.files):
            rec.write(r.key, r.payload, r.recv_ns)
    assert len(rec.files) > 1
    assert len(list(dataset.iter_bus(rec.files, ["obs"]))) == 40


def test_bus_message_wrapper_matches_protobuf():
    from vlnav.common import recording_schema as schema

    payload = bytes(np.random.default_rng(0).integers(0, 256, 300_000, dtype=np.uint8))
    data = schema.encode("vlnav/r/obs/w0/e0", payload, 1_700_000_000_123_456_789)
    assert schema.decode(data) == ("vlnav/r/obs/w0/e0", payload, 1_700_000_000_123_456_789)
    msg = schema.message_class()(key="k", payload=b"\x00\x01", recv_ns=5)
    assert schema.encode("k", b"\x00\x01", 5) == msg.SerializeToString()
    assert schema.bus_topic("vlnav/r/obs/w0/enc3") == "/bus/obs/w0"
    assert schema.bus_topic("vlnav/r/act/expert/w1") == "/bus/act/expert/w1"


def test_camera_frame_looks_forward_and_down():
    from vlnav.services.recorder.scene import camera_in_base_link

    _t, (x, y, z, w) = camera_in_base_link(10.0)
    # Rotate the optical z axis (viewing direction) into base_link.
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    np.testing.assert_allclose(r @ [0, 0, 1], [np.cos(np.radians(10)), 0, -np.sin(np.radians(10))], atol=1e-9)
    np.testing.assert_allclose(r @ [1, 0, 0], [0, -1, 0], atol=1e-9)  # image right = robot's right


def test_bad_settings_quote_the_value():
    from vlnav.services.recorder.config import LiveConfig, RecorderConfig, ViewConfig

    with pytest.raises(ValueError, match="'jpeg'"):
        ViewConfig(images="jpeg")
    with pytest.raises(ValueError, match="'brotli'"):
        RecorderConfig(run="r", out_dir="x", compression="brotli")
    with pytest.raises(ValueError, match="a/b"):
        RecorderConfig(run="a/b", out_dir="x")
    with pytest.raises(ValueError, match="70000"):
        LiveConfig(run="r", port=70000)


def test_record_options_match_config_fields():
    import typer.main

    from vlnav.services.cli import app
    from vlnav.services.recorder.config import RecorderConfig, ViewConfig

    cmd = next(c for c in typer.main.get_command(app).commands.values() if c.name == "record")
    options = {p.name for p in cmd.params}
    wanted = ({f.name for f in fields(RecorderConfig)} | {f.name for f in fields(ViewConfig)}) - {
        "view",
        "out_dir",
        "stats_interval_s",
        "max_envs_viewed",
        "drain_idle_s",
        "drain_max_s",
    }
    assert wanted - {"ident"} <= options and "ident" in options


def test_each_command_reads_its_settings_from_its_config(tmp_path):
    import json

    from vlnav.common import config
    from vlnav.services.recorder.config import RecorderConfig, ReplayConfig

    # The view fields are options of `record` itself.
    proc = subprocess.run(
        [*VLNAV, "record", "--out", str(tmp_path / "o"), "--images", "png", "--id", "r2", "--print-config"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert config.build(RecorderConfig, json.loads(proc.stdout)) == RecorderConfig(
        out_dir=str(tmp_path / "o"), images="png", ident="r2"
    )
    # A config file may spell the replay rate as the command line does.
    (tmp_path / "replay.toml").write_text('files = ["a.mcap"]\nrate = "max"\n')
    assert config.load_config(ReplayConfig, tmp_path / "replay.toml").rate is None
    proc = subprocess.run([*VLNAV, "replay", "a.mcap", "--rate", "0"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "'0'" in proc.stderr and "Traceback" not in proc.stderr
