"""The live view (powerbeam.view): a Foxglove WebSocket client sees what the plant published, nothing upstream
waits for the view, and bad or stalled clients cost the others nothing.

The client (powerbeam.view_client) speaks foxglove-sdk's ``foxglove.sdk.v1`` subprotocol with ``websockets``;
what it decodes is compared with the recorder's MCAP file of the same run (another process, another path).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import psutil
import pytest
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader

from powerbeam.config import parse_run_config
from powerbeam.launcher import launch
from powerbeam.processes import ProcessGroup
from powerbeam.processes import free_port as pick_port
from powerbeam.view import ViewBridge, ViewConfig, ViewError, exposure_warning, parse_address
from powerbeam.view_client import ViewClient
from protocol import encode_frame
from protocol import powerbeam_pb2 as pb
from protocol.messages import Frame
from protocol.session import TransportConfig, loopback
from recorder.replay import republish
from tests.helpers import assert_one_line

RIG = "sim"
FRAME = f"powerbeam/{RIG}/frame"
PREVIEW = f"powerbeam/{RIG}/preview/pva"
COMMAND = f"powerbeam/{RIG}/command"
STATUS = f"powerbeam/{RIG}/status/controller"
IMAGE_RATE = 20.0


def recorded(path: Path, topic: str) -> tuple[bytes, list[pb.Frame]]:
    """The schema and the decoded messages of one recorded topic."""
    out, schema = [], b""
    with open(path, "rb") as f:
        for sch, _channel, message in make_reader(f).iter_messages(topics=[topic]):
            schema = sch.data
            msg = pb.Frame() if topic == FRAME else pb.Status()
            msg.ParseFromString(message.data)
            out.append(msg)
    return schema, out


def normalised(frame: pb.Frame) -> np.ndarray:
    pixels = np.frombuffer(frame.image.data, dtype="<f4").astype(np.float64)
    return (pixels / pixels.max()).astype(np.float32)


def watch(url: str, topics: list[str], got: dict, ready: threading.Event | None = None) -> threading.Thread:
    """A client thread: connect (retrying until the view serves), subscribe to ``topics``, collect until closed."""

    def run() -> None:
        try:
            with ViewClient(url, connect_timeout_s=60) as client:
                client.wait_for(topics, timeout_s=60)
                got["channels"] = dict(client.channels)
                got["schemas"] = {t: client.schema(t) for t in topics}
                client.subscribe(topics)
                if ready:
                    ready.set()
                got["messages"] = client.collect(120)
        except Exception as exc:  # reported by the test, not lost in a thread
            got["error"] = repr(exc)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A lockstep loop with recorder and view; a client watching it from the start to the end."""
    tmp = tmp_path_factory.mktemp("live")
    port = pick_port()
    config = parse_run_config({"seed": 7, "controller": {"exchanges": 5000},
                               "recorder": {"out": str(tmp / "run.mcap")},
                               "view": {"enabled": True, "listen": f"127.0.0.1:{port}", "image_rate_hz": IMAGE_RATE}})
    got: dict = {}
    threads = []
    summary = launch(config, workdir=str(tmp / "logs"),
                     on_start=lambda _children: threads.append(
                         watch(f"ws://127.0.0.1:{port}", [FRAME, PREVIEW, COMMAND, STATUS], got)))
    threads[0].join(30)
    assert "error" not in got, got.get("error")
    return tmp / "run.mcap", summary, got


@pytest.mark.hil
def test_channels_advertised_with_the_recorders_schemas(live_run) -> None:
    path, _summary, got = live_run
    channels = got["channels"]
    assert channels[FRAME]["schemaName"] == "powerbeam.v1.Frame"
    assert channels[PREVIEW]["schemaName"] == "foxglove.RawImage"
    for topic in (FRAME, PREVIEW, COMMAND, STATUS):
        assert channels[topic]["encoding"] == "protobuf" and channels[topic]["schemaEncoding"] == "protobuf"
        names = {m.name for f in FileDescriptorSet.FromString(got["schemas"][topic]).file for m in f.message_type}
        assert channels[topic]["schemaName"].rsplit(".", 1)[-1] in names
    for topic in (FRAME, STATUS):
        assert got["schemas"][topic] == recorded(path, topic)[0], f"{topic}: not the recording's schema"


@pytest.mark.hil
def test_frames_and_images_equal_what_the_plant_published(live_run) -> None:
    path, summary, got = live_run
    _, frames = recorded(path, FRAME)
    assert len(frames) == summary["exchanges"]
    by_seq = {f.seq: f for f in frames}
    by_time = {f.publish_time_ns: f for f in frames}
    live = [m for m in got["messages"] if m.topic == FRAME]
    assert len(live) > 20, "the view served too few frames to check"
    # By default the view asks the plant for its latest frame once per image period instead of taking all.
    assert np.diff([m.log_time_ns for m in live]).min() >= 1e9 / IMAGE_RATE
    assert summary["view"]["frames"] < summary["exchanges"] / 10
    for m in live:
        frame = pb.Frame.FromString(m.data)
        mine = by_seq[frame.seq]
        assert not frame.HasField("image"), "the live frame channel carries no pixels (they go on preview/pva)"
        assert frame.metric == mine.metric and list(frame.control) == list(mine.control)
        assert frame.publish_time_ns == mine.publish_time_ns
    images = [m for m in got["messages"] if m.topic == PREVIEW]
    assert len(images) >= 10
    for m in images:
        img = RawImage.FromString(m.data)
        frame = by_time[img.timestamp.ToNanoseconds()]
        assert (img.width, img.height, img.encoding) == (frame.image.width, frame.image.height, "32FC1")
        assert np.array_equal(np.frombuffer(img.data, dtype="<f4"), normalised(frame))
    gaps = np.diff([m.log_time_ns for m in images])
    assert gaps.min() >= 1e9 / IMAGE_RATE, f"images closer than 1/{IMAGE_RATE:g} s: {gaps.min() / 1e6:.1f} ms"
    statuses = [pb.Status.FromString(m.data) for m in got["messages"] if m.topic == STATUS]
    assert statuses and all(s.node == "controller" for s in statuses) and statuses[-1].phase == "run"
    view = summary["view"]
    assert view["images"] >= len(images)


@pytest.mark.hil
def test_view_killed_mid_run_costs_the_loop_nothing(tmp_path, free_port) -> None:
    config = parse_run_config({"seed": 3, "controller": {"exchanges": 4000},
                               "recorder": {"out": str(tmp_path / "r.mcap")},
                               "view": {"enabled": True, "listen": f"127.0.0.1:{free_port}"}})
    killed: dict = {}

    def kill_view(children) -> None:
        view = next(c for c in children if c.name == "view")

        def kill() -> None:
            got = {}
            ready = threading.Event()
            watch(f"ws://127.0.0.1:{free_port}", [FRAME], got, ready)
            ready.wait(60)
            time.sleep(0.5)  # mid-run: the client has been served for a while
            view.process.send_signal(signal.SIGKILL)
            killed["at"] = time.monotonic()

        threading.Thread(target=kill, daemon=True).start()

    summary = launch(config, workdir=str(tmp_path / "logs"), on_start=kill_view)
    assert "at" in killed
    assert summary["exchanges"] == 4000
    assert "exit -9" in summary["view"]["failed"]
    rec = summary["recording"]
    assert rec["dropped"] == 0 and rec["channels"][FRAME]["messages"] == 4000
    _, frames = recorded(tmp_path / "r.mcap", FRAME)
    assert [f.seq for f in frames] == list(range(1, 4001))


@pytest.mark.hil
def test_stalled_client_is_skipped_and_memory_stays_bounded(tmp_path, free_ports) -> None:
    """A client that stops reading: the view's backlog for it drops its oldest messages, so the view's memory
    stays bounded over thousands of 256 KiB images (every frame is an image here), and another client is
    still served. (What the loop's rate does with a stalled client is measured by ``powerbeam bench view``.)"""
    zenoh_port, ws_port = free_ports(2)
    backlog, exchanges = 32, 8000
    with ProcessGroup(tmp_path) as group:
        group.powerbeam("plant", "plant", "--listen", loopback(zenoh_port))
        view = group.powerbeam("view", "view", "--connect", loopback(zenoh_port), "--listen", f"127.0.0.1:{ws_port}",
                               "--image-rate", "10000", "--every-frame", "--backlog", str(backlog), "--json",
                               "--summary", str(tmp_path / "view.json"))
        url = group.wait_ready(view)
        # websockets stops reading the socket once max_queue messages wait unread: this client never reads.
        stalled = ViewClient(url, 30, max_queue=1)
        stalled.ws.close_timeout = 0.1
        stalled.wait_for([FRAME, PREVIEW])
        stalled.subscribe([FRAME, PREVIEW])
        reader = ViewClient(url, 30)
        reader.wait_for([FRAME, PREVIEW])
        reader.subscribe([FRAME, PREVIEW])
        start_mb = rss_mb(view)
        controller = group.powerbeam("controller", "controller", "--connect", loopback(zenoh_port), "--exchanges",
                                     str(exchanges), "--json", "--summary", str(tmp_path / "controller.json"))
        served = reader.collect(3.0)  # the loop is running and the stalled client's buffers fill
        group.wait_for(controller, 120)
        served += reader.collect(1.0)
        end_mb = rss_mb(view)
        view_niceness = {os.getpriority(os.PRIO_PROCESS, t.id) for t in psutil.Process(view.process.pid).threads()}
    summary = json.loads((tmp_path / "controller.json").read_text())
    view_summary = json.loads((tmp_path / "view.json").read_text())
    assert summary["exchanges"] == exchanges
    assert view_summary["images"] > 1000, "too few images to have filled an unbounded queue"
    # Unbounded, the stalled client's queue would hold every image: > 1000 x 256 KiB = 250 MiB. Bounded: the
    # backlog (32 images = 8 MiB), the socket buffers, the reading client's backlog, the allocator's slack.
    assert end_mb - start_mb < 64, f"view grew {end_mb - start_mb:.0f} MiB"
    assert sum(m.topic == PREVIEW for m in served) > 100, "the reading client was not served beside the stalled one"
    assert view_niceness == {19}, f"the view's threads run at niceness {view_niceness}, not 19"
    print(f"view RSS {start_mb:.0f} -> {end_mb:.0f} MiB over {view_summary['images']} images")


def rss_mb(child) -> float:
    return psutil.Process(child.process.pid).memory_info().rss / 2**20


@contextmanager
def bridge(transport: TransportConfig, **settings):
    """An in-process view on a free port; yields (bridge, url)."""
    ready: queue.Queue = queue.Queue()
    niceness = os.getpriority(os.PRIO_PROCESS, 0)
    view = ViewBridge(ViewConfig(port=0, transport=transport, **settings), on_ready=ready.put)
    errors: list = []
    thread = threading.Thread(target=lambda: _run(view, errors), daemon=True)
    thread.start()
    try:
        yield view, ready.get(timeout=30)
    finally:
        view.request_stop()
        thread.join(30)
    assert not errors, errors
    assert os.getpriority(os.PRIO_PROCESS, 0) == niceness, "an in-process bridge changed its host's priority"


def _run(view: ViewBridge, errors: list) -> None:
    try:
        view.run()
    except Exception as exc:
        errors.append(exc)


def frame(seq: int) -> Frame:
    image = np.arange(16 * 16, dtype=np.float32).reshape(16, 16) * (seq % 5 + 1)
    return Frame(seq=seq, command_seq=seq, sim_time_s=seq * 1e-3, metric=seq / 1000, image=image,
                 control=np.array([seq, -seq], float), pixel_pitch_m=1e-3, publish_time_ns=time.time_ns())


@contextmanager
def publishing(port: int, period_s: float):
    """A Zenoh session listening on ``port`` that publishes numbered frames every ``period_s`` in a thread."""
    source = TransportConfig(listen=(loopback(port),)).open()
    stop = threading.Event()

    def publish() -> None:
        seq = 0
        while not stop.is_set():
            seq += 1
            source.put(FRAME, encode_frame(frame(seq)))
            time.sleep(period_s)

    publisher = threading.Thread(target=publish, daemon=True)
    publisher.start()
    try:
        yield
    finally:
        stop.set()
        publisher.join(5)
        source.close()


@pytest.mark.hil
def test_bad_clients_are_answered_and_the_others_served(free_ports) -> None:
    port = free_ports(1)[0]
    with publishing(port, 0.005), bridge(TransportConfig(connect=(loopback(port),)), every_frame=True) as (_v, url):
        with ViewClient(url) as good, ViewClient(url) as bad:
            for client in (good, bad):
                client.wait_for([FRAME])
            assert good.server_info["capabilities"] == [], "the view is read-only: no publish, parameters, services"
            good.subscribe([FRAME])
            before = good.collect(1.0)
            for junk in ("not json", json.dumps({"op": "no-such-op"}), json.dumps({"op": "subscribe"}),
                         json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": 99999}]})):
                bad.ws.send(junk)
            bad.ws.send(b"\x7f\x00\x01")
            bad.collect(1.0)
            after = good.collect(1.0)
    assert len(bad.status) >= 4, bad.status
    assert len(before) > 50 and len(after) > 50, "the good client stopped being served"
    seqs = [pb.Frame.FromString(m.data).seq for m in before + after]
    assert seqs == sorted(seqs)


@pytest.mark.hil
def test_replay_is_served_like_a_live_loop(live_run, free_ports) -> None:
    path = live_run[0]
    _, frames = recorded(path, FRAME)
    by_time = {f.publish_time_ns: f for f in frames}
    port = free_ports(1)[0]
    with bridge(TransportConfig(connect=(loopback(port),)), image_rate_hz=50) as (view, url):
        got: dict = {}
        ready = threading.Event()
        thread = watch(url, [FRAME, PREVIEW], got, ready)
        assert ready.wait(60)
        # A replay answers no latest-frame query: after FALLBACK_S the view subscribes to every frame instead.
        republish(path, TransportConfig(listen=(loopback(port),)), speed=0.5, topics=[FRAME], wait_for=("view",))
        time.sleep(0.5)
    thread.join(30)
    images = [RawImage.FromString(m.data) for m in got["messages"] if m.topic == PREVIEW]
    assert len(images) >= 10
    for img in images:
        assert np.array_equal(np.frombuffer(img.data, dtype="<f4"), normalised(by_time[img.timestamp.ToNanoseconds()]))
    live = [pb.Frame.FromString(m.data) for m in got["messages"] if m.topic == FRAME]
    assert len(live) > 500 and all(f.metric == by_time[f.publish_time_ns].metric for f in live)
    assert view.counts["frames"] > 500, "the view did not fall back to taking every frame"


def test_addresses_and_exposure() -> None:
    assert parse_address("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("8765", "host:", ":8765", "host:port", "h:70000"):
        with pytest.raises(ViewError):
            parse_address(bad)
    # Strings only: exposure_warning opens no socket (every test binds 127.0.0.1).
    for local in ("127.0.0.1", "::1", "localhost", "127.0.0.2"):
        assert exposure_warning(local) is None
    for exposed in ("0.0.0.0", "192.168.1.5", "::", "rig-pc.lab"):
        assert "no authentication" in exposure_warning(exposed)


@pytest.mark.hil
def test_cli_errors_are_one_line() -> None:
    import socket
    import subprocess

    from tests.helpers import ENTRY

    bad = subprocess.run(ENTRY + ["view", "--listen", "nonsense"], capture_output=True, text=True, timeout=60)
    assert bad.returncode != 0
    assert_one_line(bad.stderr, "is not HOST:PORT")
    port = pick_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))
        s.listen()
        busy = subprocess.run(ENTRY + ["view", "--listen", f"127.0.0.1:{port}", "--connect",
                                       "tcp/127.0.0.1:1"], capture_output=True, text=True, timeout=60)
        assert busy.returncode != 0
        assert_one_line(busy.stderr, "cannot serve on")
        run = subprocess.run(ENTRY + ["run", "--view", "--view-listen", f"127.0.0.1:{port}", "--no-record"],
                             capture_output=True, text=True, timeout=60)
        assert run.returncode != 0
        assert_one_line(run.stderr, "view: cannot listen on")


@pytest.mark.hil
def test_the_foxglove_layout_works_live_unchanged(live_run) -> None:
    """Every topic and message path of docs/foxglove/powerbeam-layout.json resolves in what the view served,
    decoded with the schema the view advertised (as Foxglove would decode it)."""
    from google.protobuf import descriptor_pool, message_factory

    from tests.test_channels_foxglove import LAYOUT, layout_paths, plain, resolve, split

    _path, _summary, got = live_run
    decoded: dict[str, list[dict]] = {}
    for topic, schema in got["schemas"].items():
        pool = descriptor_pool.DescriptorPool()
        for file in FileDescriptorSet.FromString(schema).file:
            pool.Add(file)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(got["channels"][topic]["schemaName"]))
        decoded[topic] = [plain(cls.FromString(m.data)) for m in got["messages"] if m.topic == topic]
    for panel, path in layout_paths(json.loads(LAYOUT.read_text())):
        topic, parts = split(path)
        assert decoded.get(topic), f"{panel}: nothing served on {topic}"
        if parts:
            values = [v for m in decoded[topic] for v in resolve(m, parts)]
            assert values, f"{panel}: {path} resolves to nothing live"


@pytest.mark.hil
def test_frames_cross_zenoh_only_while_a_client_watches_them(free_ports) -> None:
    """No client on the frame or preview channel: the view holds no frame subscription, so the plant sends it
    nothing (the ``idle`` arm of ``powerbeam bench view``); the first subscription declares it, the last
    client's leaving undeclares it."""
    port = free_ports(1)[0]
    with publishing(port, 0.002), bridge(TransportConfig(connect=(loopback(port),)), every_frame=True) as (view, url):
        with ViewClient(url) as client:
            client.wait_for([FRAME, COMMAND])
            client.subscribe([COMMAND])
            time.sleep(1.0)
            assert view.counts["frames"] == 0, "frames reached the view with no one watching them"
            client.subscribe([PREVIEW if PREVIEW in client.channels else FRAME])
            assert len(client.collect(2.0)) > 0
            assert view.counts["frames"] > 100
        time.sleep(1.0)  # the client left: its subscriptions went with it
        taken = view.counts["frames"]
        time.sleep(1.0)
        assert view.counts["frames"] == taken, "the frame subscription outlived the last client"


@pytest.mark.hil
def test_the_plant_answers_its_latest_frame(tmp_path, free_ports) -> None:
    """protocol: powerbeam/<rig>/frame/latest answers the plant's latest frame, payload and head as published
    (the head decodes to the payload's fields without the pixels), newer on each query while frames flow."""
    from protocol.codec import decode_frame, decode_frame_head
    from tests.helpers import wait_answering

    port = free_ports(1)[0]
    with ProcessGroup(tmp_path) as group:
        group.powerbeam("plant", "plant", "--listen", loopback(port), "--mode", "freerun", "--frame-rate", "200")
        session = TransportConfig(connect=(loopback(port),)).open()
        try:
            wait_answering(session, RIG)
            seqs = []
            for _ in range(3):
                time.sleep(0.1)
                replies = [r.ok for r in session.get(f"powerbeam/{RIG}/frame/latest", timeout=5) if r.ok is not None]
                assert len(replies) == 1
                whole = decode_frame(replies[0].payload.to_bytes())
                head = decode_frame_head(replies[0].attachment.to_bytes())
                assert whole.image is not None and whole.image.shape == (256, 256) and head.image is None
                assert (head.seq, head.metric, head.publish_time_ns) == (whole.seq, whole.metric, whole.publish_time_ns)
                assert np.array_equal(head.control, whole.control)
                seqs.append(whole.seq)
            assert seqs == sorted(seqs) and seqs[-1] > seqs[0]
        finally:
            session.close()


def test_preview_encoder_writes_the_raw_image_protobuf_would() -> None:
    """The hand-written RawImage (header by protobuf, pixels appended) parses as the message protobuf builds from
    the same fields, its pixels the frame's over its peak; an earlier preview is not changed by a later one (the
    normalised pixels live in a reused buffer); an all-zero frame stays zero."""
    from recorder.channels import PreviewEncoder

    rng = np.random.default_rng(3)
    images = [rng.random((24, 32), dtype=np.float32) * 7, rng.random((24, 32), dtype=np.float32),
              np.zeros((24, 32), np.float32)]
    encoder = PreviewEncoder()
    previews = []
    for seq, image in enumerate(images, start=1):
        payload = encode_frame(Frame(seq=seq, command_seq=seq, sim_time_s=0.0, metric=0.5, image=image,
                                     control=np.zeros(2), pixel_pitch_m=1e-3, publish_time_ns=seq * 10**9 + 5))
        decoded = encoder.decode(payload)
        previews.append(encoder.image(decoded.image, decoded.publish_time_ns))
    for seq, (image, data) in enumerate(zip(images, previews, strict=True), start=1):
        peak = image.max()
        shown = image / peak if peak > 0 else image
        want = RawImage(width=32, height=24, encoding="32FC1", step=32 * 4, frame_id="pva",
                        data=shown.astype("<f4").tobytes())
        want.timestamp.FromNanoseconds(seq * 10**9 + 5)
        assert RawImage.FromString(data) == want, f"preview {seq}"


def test_alternating_windows_take_only_intervals_inside_one_window() -> None:
    """The alternating bench's windows from the plant's 1 Hz status: a loop at 1000 exchanges/s unwatched and
    900 watched, toggled every 6 s at times that fall between status messages, measures exactly 0.9; an interval
    that straddles a toggle, or one that starts within the settling time, would mix the two rates."""
    from powerbeam.view_bench import _windows

    t0 = 10**18
    toggles = [(t0 + int((6 * k + 0.3) * 1e9), k % 2 == 0) for k in range(10)]

    def rate(t: float) -> float:
        k = int((t - 0.3) // 6)
        return 900.0 if k >= 0 and k % 2 == 0 else 1000.0

    status, frames = [], 0.0
    for i in range(64):  # the counter at each status: the rate integrated in 1 ms steps
        status.append((t0 + i * 10**9, int(round(frames))))
        frames += sum(rate(i + j / 1000) for j in range(1000)) / 1000
    windows = _windows(status, toggles, settle_s=0.5)
    assert len(windows) == 9 and all(w["seconds"] == 5.0 for w in windows), windows
    for w in windows:
        assert w["frames"] / w["seconds"] == (900.0 if w["watching"] else 1000.0), w
