"""Recorder, replay, report, recover: MCAP read by generic tools, nothing lost, bit-exact replay."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from powerbeam.config import parse_run_config
from powerbeam.launcher import launch
from powerbeam.reevaluate import reevaluate
from protocol import decode_command, encode_command, encode_frame
from protocol.messages import Command, Frame
from recorder.reading import RecordingError, RecordingScan
from recorder.recover import recover
from recorder.report import report
from recorder.service import fresh_path
from recorder.writer import RecordingWriter, WriterConfig
from tests.helpers import ENTRY as POWERBEAM
from tests.helpers import Tap, descendants, service, wait_exit


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory) -> tuple[Path, dict]:
    tmp = tmp_path_factory.mktemp("run")
    path = tmp / "run.mcap"
    summary = launch(parse_run_config({"seed": 4, "controller": {"exchanges": 600}, "recorder": {"out": str(path)}}),
                     workdir=str(tmp / "logs"))
    return path, summary


@pytest.mark.hil
def test_generic_reader_sees_everything(recorded_run) -> None:
    path, summary = recorded_run
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        info = reader.get_summary()
        topics = {c.topic: c for c in info.channels.values()}
        for channel in info.channels.values():
            assert channel.schema_id in info.schemas, channel.topic  # every channel has its schema embedded
        assert {"powerbeam/sim/frame", "powerbeam/sim/command", "powerbeam/sim/preview/pva",
                "powerbeam/sim/alive", "powerbeam/sim/info"} <= set(topics)
        assert any(t.startswith("powerbeam/sim/status/") for t in topics)
        frames, commands, previews = [], [], []
        for _schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=["powerbeam/sim/frame", "powerbeam/sim/command", "powerbeam/sim/preview/pva"]
        ):
            if channel.topic.endswith("frame"):
                frames.append(decoded.seq)
                assert message.sequence == decoded.seq and message.publish_time == decoded.publish_time_ns
                assert message.log_time >= message.publish_time - 5_000_000  # received after sent (same host)
            elif channel.topic.endswith("command"):
                commands.append(decoded.seq)
            else:
                previews.append(decoded)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert sorted(frames) == list(range(1, 601)), "every frame exactly once"
    assert sorted(commands) == list(range(1, 601)), "every command exactly once"
    assert previews
    assert info.schemas[topics["powerbeam/sim/preview/pva"].schema_id].name == "foxglove.RawImage"
    p = previews[0]
    assert (p.width, p.height, p.encoding, p.step) == (256, 256, "32FC1", 1024)
    assert 0.99 <= np.frombuffer(p.data, np.float32).max() <= 1.0
    assert {"software", "run_config", "rig_description", "recorder_summary"} <= set(metadata)
    assert json.loads(metadata["run_config"]["seed"]) == 4
    # The run_config metadata is the whole RunConfig the run was launched with, complete by construction.
    scan = RecordingScan(path)
    for _ in scan.messages(["*/info"]):
        pass
    run = parse_run_config(scan.run_config())
    assert run == parse_run_config({"seed": 4, "controller": {"exchanges": 600}, "recorder": {"out": str(path)}})
    assert metadata["rig_description"]["scenario"] == "tracking"
    assert json.loads(metadata["recorder_summary"]["dropped"]) == 0
    assert summary["recording"]["dropped"] == 0
    assert summary["recording"]["channels"]["powerbeam/sim/frame"]["messages"] == 600


@pytest.mark.hil
def test_open_loop_replay_reproduces_spgd_exactly(recorded_run) -> None:
    path, _ = recorded_run
    r = reevaluate(path, "spgd")
    assert r["exact"] and r["commands_compared"] == 600 and r["seed"] == 4
    other = reevaluate(path, "spgd", seed=5)
    assert not other["exact"] and other["max_abs_diff_all"] > 0
    out = subprocess.run(POWERBEAM + ["replay", str(path), "--controller", "spgd", "--fail-above", "0"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and "reproduced exactly" in out.stdout


@pytest.mark.hil
def test_replay_is_byte_identical(recorded_run, tmp_path, free_ports) -> None:
    path, _ = recorded_run
    (port,) = free_ports(1)
    tap = Tap("replayed", connect=[port])
    try:
        replay = service("replay", tmp_path, "replay", str(path), "--speed", "max", "--listen",
                         f"tcp/127.0.0.1:{port}", "--rename-rig", "replayed", "--wait-for", "tap")
        assert wait_exit(replay) == 0, (tmp_path / "replay.log").read_text()
        tap.wait_frames(600, timeout_s=10)
    finally:
        tap.close()
    scan = RecordingScan(path)
    recorded = {"frame": [], "command": []}
    for msg in scan.messages(["*/frame", "*/command"]):
        recorded[msg.topic.rsplit("/", 1)[-1]].append(msg.data)
    assert tap.frames == recorded["frame"]
    assert tap.commands == recorded["command"]


@pytest.mark.hil
def test_replay_with_timing(recorded_run, tmp_path, free_ports) -> None:
    """--speed 4 replays a recording in about a quarter of its span: more than 0.9 of a quarter (pacing applied)
    and less than half (not played at speed 1 or 2), timed inside the replayer."""
    path, _ = recorded_run
    scan = RecordingScan(path)
    # 40 of the run's 34-byte commands re-stamped 100 ms apart: a 3.9 s span, against which publishing them
    # (milliseconds) and a loaded machine's scheduling delays are small (the run itself spans under a second,
    # where they were not: CI once measured more than half of it).
    paced = tmp_path / "paced.mcap"
    writer = RecordingWriter(paced, metadata=scan.metadata)
    commands = list(scan.messages(["*/command"]))[:40]
    t0 = commands[0].log_time
    for i, msg in enumerate(commands):
        writer.submit(msg.topic, msg.data, t0 + i * 100_000_000)
    writer.close()
    recorded_s = 3.9
    out = subprocess.run(POWERBEAM + ["replay", str(paced), "--speed", "4", "--topic", "*/command", "--listen",
                                      f"tcp/127.0.0.1:{free_ports(1)[0]}", "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["published"] == {"powerbeam/sim/command": 40}
    assert result["recorded_s"] == pytest.approx(recorded_s, rel=1e-9)
    assert recorded_s / 4 * 0.9 <= result["elapsed_s"] < recorded_s / 2, (result["elapsed_s"], recorded_s)


@pytest.mark.hil
def test_report_figures_and_summary(recorded_run, tmp_path) -> None:
    path, _ = recorded_run
    out = subprocess.run(POWERBEAM + ["report", str(path), "-o", str(tmp_path), "--json"], capture_output=True,
                         text=True)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["complete"] and s["exchanges"] == 600 and s["frames"]["missing"] == 0
    assert s["commands"]["count"] == 600 and s["phases"][0]["name"] == "run"
    assert s["mean_metric"] > 0.9
    for name in ("metric.png", "controls.png", "pva_snapshots.png", "latency.png"):
        assert (tmp_path / name).stat().st_size > 1000


@pytest.mark.hil
def test_a_command_with_too_few_channels_is_not_a_command(recorded_run, tmp_path) -> None:
    """Report and replay decode with the rig's K: a recorded command one channel short is undecodable."""
    path, _ = recorded_run
    scan = RecordingScan(path)
    bad = tmp_path / "short.mcap"
    writer = RecordingWriter(bad, metadata=scan.metadata)
    for msg in scan.messages():
        data = msg.data
        if msg.topic.endswith("/command"):
            cmd = decode_command(data)
            if cmd.seq == 10:
                data = encode_command(Command(seq=cmd.seq, frame_seq=cmd.frame_seq, control=cmd.control[:-1],
                                              kind=cmd.kind, publish_time_ns=cmd.publish_time_ns))
        writer.submit(msg.topic, data, msg.log_time)
    writer.close()
    s = report(bad)
    assert s["undecodable"] == 1 and s["commands"]["count"] == 599
    with pytest.raises(RecordingError, match="command does not decode.*K = "):
        reevaluate(bad, "spgd")


@pytest.mark.hil
def test_truncated_and_bad_files(recorded_run, tmp_path, capsys) -> None:
    path, _ = recorded_run
    data = path.read_bytes()
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(data[: len(data) // 2])
    out = subprocess.run(POWERBEAM + ["report", str(broken), "-o", str(tmp_path / "r"), "--json"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert not s["complete"] and 0 < s["exchanges"] < 600
    r = recover(broken, tmp_path / "fixed.mcap")
    assert not r["source_complete"] and r["lost_bytes"] > 0
    with open(tmp_path / "fixed.mcap", "rb") as fh:
        fixed = make_reader(fh).get_summary()
    assert fixed.statistics.message_count == r["messages"]
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap at all")
    from powerbeam.cli import main  # the console entry point, in this process (one interpreter start per case less)

    for args in (["report", str(tmp_path / "junk.mcap")], ["replay", str(tmp_path / "junk.mcap")],
                 ["recover", str(tmp_path / "junk.mcap"), "-o", str(tmp_path / "o.mcap")],
                 ["report", str(tmp_path / "missing.mcap")], ["replay", str(path), "--speed", "-1"]):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_:
            main(args)
        err = capsys.readouterr().err
        assert exit_.value.code not in (0, None) and "Traceback" not in err, args
        assert len(err.strip().splitlines()) == 1, err
    with pytest.raises(RecordingError, match="differ"):
        recover(path, path)


@pytest.mark.hil
def test_kill_9_recorder_then_recover(tmp_path, free_ports) -> None:
    plant_port, ctrl_port, rec_port = free_ports(3)
    out = tmp_path / "killed.mcap"
    plant = service("plant", tmp_path, "plant", "--listen", f"tcp/127.0.0.1:{plant_port}")
    ctrl = service("controller", tmp_path, "controller", "--listen", f"tcp/127.0.0.1:{ctrl_port}", "--connect",
                   f"tcp/127.0.0.1:{plant_port}", "--exchanges", "0", "--wait-for", "recorder", "--quiet")
    rec = service("recorder", tmp_path, "record", "--listen", f"tcp/127.0.0.1:{rec_port}", "--connect",
                  f"tcp/127.0.0.1:{plant_port}", "--connect", f"tcp/127.0.0.1:{ctrl_port}", "--expect", "plant",
                  "--expect", "controller", "--out", str(out), "--chunk-interval", "0.5")
    tap = Tap("sim", connect=[plant_port])
    try:
        tap.wait_frames(1, timeout_s=30)
        time.sleep(3.0)
        frames_before = list(tap.frames)
        t_kill = time.time_ns()
        rec.process.send_signal(signal.SIGKILL)
        rec.process.wait()
    finally:
        tap.close()
        ctrl.stop()
        plant.stop()
    from protocol import decode_frame

    old = [f.seq for f in map(decode_frame, frames_before) if f.publish_time_ns < t_kill - 1_500_000_000]
    assert len(old) > 100
    result = recover(out, tmp_path / "fixed.mcap")
    assert not result["source_complete"]
    kept = {m.sequence for m in RecordingScan(tmp_path / "fixed.mcap").messages(["*/frame"])}
    assert set(old) <= kept, f"{len(set(old) - kept)} frames older than 1.5 s lost"
    assert not descendants()


def test_writer_counts_drops_and_rotates(tmp_path) -> None:
    frame = encode_frame(Frame(seq=1, command_seq=1, sim_time_s=0, metric=0.5, image=np.zeros((64, 64), np.float32),
                               control=np.zeros(2), pixel_pitch_m=1.0))
    config = WriterConfig(max_queue_bytes=len(frame) * 3, preview_hz=0, overload="drop")
    w = RecordingWriter(tmp_path / "tiny.mcap", config)
    w._cond.acquire()  # hold the worker off so the queue fills up
    try:
        accepted = [w.submit("powerbeam/sim/frame", frame, i) for i in range(10)]
    finally:
        w._cond.release()
    s = w.close()
    assert accepted.count(True) == 3 and s["channels"]["powerbeam/sim/frame"]["dropped"] == 7
    with open(tmp_path / "tiny.mcap", "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert json.loads(meta["recorder_summary"]["dropped"]) == 7

    frame = encode_frame(Frame(seq=1, command_seq=1, sim_time_s=0, metric=0.5, pixel_pitch_m=1.0,
                               image=np.random.default_rng(0).random((64, 64), np.float32), control=np.zeros(2)))
    w = RecordingWriter(tmp_path / "rot.mcap", WriterConfig(rotate_bytes=200_000, chunk_interval_s=0.01,
                                                            chunk_size=10_000, preview_hz=0))
    for i in range(100):
        w.submit("powerbeam/sim/frame", frame, i)
        time.sleep(0.002)
    s = w.close()
    assert len(s["files"]) > 1 and s["messages"] == 100
    total = sum(sum(1 for _ in RecordingScan(f).messages()) for f in s["files"])
    assert total == 100


def test_a_payload_on_the_frame_key_that_is_no_frame_gets_no_preview_and_stops_nothing(tmp_path) -> None:
    """A foreign publisher's bytes on the frame key are recorded as sent, say once why they have no preview, and
    the writer goes on recording and previewing the real frames after them."""
    frame = encode_frame(Frame(seq=1, command_seq=1, sim_time_s=0, metric=0.5, image=np.ones((8, 8), np.float32),
                               control=np.zeros(2), pixel_pitch_m=1.0))
    w = RecordingWriter(tmp_path / "foreign.mcap", WriterConfig(preview_hz=1e9))
    for i, data in enumerate([b"not a frame", b"\x0a\xff", frame, frame]):
        w.submit("powerbeam/sim/frame", data, (i + 1) * 10**9)
    s = w.close()
    assert s["channels"]["powerbeam/sim/frame"]["messages"] == 4
    assert s["channels"]["powerbeam/sim/preview/pva"]["messages"] == 2
    assert len(s["errors"]) == 1 and "no preview" in s["errors"][0], s["errors"]


def test_restarted_recorder_never_overwrites(tmp_path) -> None:
    p = tmp_path / "run.mcap"
    assert fresh_path(p) == p
    p.write_bytes(b"x")
    assert fresh_path(p).name == "run.1.mcap"
