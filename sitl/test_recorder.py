"""The flight recorder's MCAP files, read with the `mcap` package as a Foxglove user's tools
would: the channels and their schemas, the message counts against the flight, and
`relax replay` finding no difference.

One flight in simulated time (`relax sim --lockstep --record FILE`), one in real time with
relaxd as the simulator's child recording into a folder (`--record DIR`) on its own instance.
"""
import json
import struct
import subprocess

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from conftest import relax_bin

INSTANCE, GCS_PORT = 28, 14785  # this test's own ports (the other flights use 15-27, 3, 31)

# The simulated A1's rotation rate, Hz (sim::rplidar's default, about 5.5 revolutions a second).
REVOLUTIONS_HZ = 5.5

FOXGLOVE = {
    "/scan": "foxglove.LaserScan",
    "/vehicle/pose": "foxglove.PoseInFrame",
    "/tf": "foxglove.FrameTransform",
    "/map": "foxglove.Grid",
    "/route": "foxglove.SceneUpdate",
    "/log": "foxglove.Log",
}
RELAX = ["/relax/input", "/relax/mavlink/in", "/relax/mavlink/out", "/relax/lidar/raw",
         "/relax/observation", "/relax/action", "/relax/setpoint", "/relax/phase", "/relax/vehicle",
         "/relax/recorder"]


def read(path):
    """Channels by topic, their schemas, and the decoded JSON messages by topic."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = summary.schemas
        channels = {c.topic: c for c in summary.channels.values()}
        counts = {topic: 0 for topic in channels}
        messages = {}
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
            if channel.message_encoding == "json":
                messages.setdefault(channel.topic, []).append(json.loads(message.data))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
    return summary, schemas, channels, counts, messages, metadata, attachments


def check_recording(path, source):
    summary, schemas, channels, counts, messages, metadata, attachments = read(path)
    for topic, name in FOXGLOVE.items():
        assert topic in channels, f"{path}: no channel {topic}"
        assert schemas[channels[topic].schema_id].name == name
    for topic in RELAX:
        assert topic in channels, f"{path}: no channel {topic}"
    for c in channels.values():
        s = schemas.get(c.schema_id)
        assert s is not None and s.data, f"{c.topic} has no schema"
        assert (s.encoding, c.message_encoding) in [("jsonschema", "json"), ("protobuf", "protobuf")], c.topic
        if s.encoding == "jsonschema":
            assert json.loads(s.data)["title"] == s.name
    assert metadata["relax"]["source"] == source and metadata["relax"]["part"] == "1"
    assert "config.toml" in attachments
    assert all(c.compression == "zstd" for c in summary.chunk_indexes)

    stats = summary.statistics
    duration_s = (stats.message_end_time - stats.message_start_time) / 1e9
    scans = counts["/scan"]
    taken = sum(1 for batch in messages["/relax/input"] for e in batch["events"] if e["kind"] == "scan")
    assert scans == taken
    # Every revolution the core took (relaxd may drop one when its loop is late); the lidar
    # needs a few seconds to start.
    assert REVOLUTIONS_HZ * (duration_s - 6) < scans <= REVOLUTIONS_HZ * duration_s * 1.05, (scans, duration_s)
    assert all(len(s["ranges"]) == 360 for s in messages["/scan"])
    assert counts["/relax/setpoint"] > 0 and counts["/relax/action"] > 10
    assert counts["/relax/mavlink/in"] > 0 and counts["/relax/mavlink/out"] > 0 and counts["/relax/lidar/raw"] > 0
    phases = [p["phase"] for p in messages["/relax/phase"]]
    assert "cruising" in phases and phases[-1] == "done", phases
    grid = messages["/map"][0]
    assert grid["column_count"] > 0 and grid["fields"][0]["type"] == 1
    assert messages["/relax/recorder"][-1]["dropped"] == 0
    return duration_s


def replay(path):
    r = subprocess.run([relax_bin(), "replay", str(path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "identical" in r.stdout


def test_lockstep_recording_opens_and_replays(tmp_path):
    path = tmp_path / "farm.mcap"
    r = subprocess.run([relax_bin(), "sim", "--scenario", "farm", "--seed", "1", "--lockstep", "--record",
                        str(path), "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"recording: {path}" in r.stdout
    check_recording(path, "lockstep")
    replay(path)



def test_relaxd_records_a_realtime_flight(sim_factory, tmp_path):
    folder = tmp_path / "flights"
    sim = sim_factory(["sim", "--scenario", "empty", "--seed", "1", "--instance", str(INSTANCE), "--gcs-port",
                       str(GCS_PORT), "--record", str(folder), "--out", str(tmp_path)])
    code = sim.wait(timeout=240)
    out = sim.output()
    assert code == 0, out
    files = sorted(folder.glob("flight-*.mcap"))
    assert [f.name for f in files] == ["flight-000001.mcap"], out
    assert f"recording: {files[0]}" in out
    check_recording(files[0], "relaxd")
    replay(files[0])

    # Cut short (a power cut): the whole chunks before the cut still read, as `mcap recover`
    # keeps them (relaxd closes a chunk every second), and `relax replay` names the damage.
    data = files[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    messages = 0
    with open(cut, "rb") as f:
        try:
            for record in StreamReader(f).records:
                messages += type(record).__name__ == "Message"
        # Where the cut ends the reader: inside a chunk it raises its own errors, inside a
        # message index record (8-byte fields) struct's.
        except (McapError, EOFError, ValueError, struct.error):
            pass
    total = sum(read(files[0])[3].values())
    assert messages > total / 2, (messages, total)
    r = subprocess.run([relax_bin(), "replay", str(cut)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and str(cut) in r.stderr and "mcap recover" in r.stderr, r.stderr
