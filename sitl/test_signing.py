"""MAVLink 2 signing end to end, against the PX4 stand-in only (PX4 v1.16's SITL build has no
signing): relaxd with `[autopilot.signing]` on and `allow_unsigned_from_autopilot = false`, the
whole onboard link signed after relaxd's SETUP_SIGNING, `--start command`. A ground station's
unsigned MISSION_START is ignored (no answer); signed with pymavlink and the same key, PX4's
forwarding passes it on intact and relaxd answers ACCEPTED and flies.
"""
import json
import os
import time

from conftest import gcs_heartbeat, mavutil

RELAX_COMPONENT = 191
INSTANCE = 30  # onboard ports 14570 and 14610: no test may use them as its GCS port
GCS_PORT = 14830


def listen(gcs, seconds, texts):
    end = time.time() + seconds
    next_hb = 0.0
    while time.time() < end:
        if time.time() >= next_hb:
            gcs_heartbeat(gcs)
            next_hb = time.time() + 1.0
        m = gcs.recv_match(blocking=True, timeout=0.2)
        if m is not None and m.get_type() == "STATUSTEXT":
            texts.append(m.text)


def mission_start_acks(gcs, wait):
    gcs.mav.command_long_send(1, RELAX_COMPONENT, mavutil.mavlink.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
    acks = []
    end = time.time() + wait
    while time.time() < end:
        m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.1)
        if m is not None and m.command == mavutil.mavlink.MAV_CMD_MISSION_START:
            acks.append(m.result)
    return acks


def test_only_a_signed_mission_start_is_obeyed(sim_factory, tmp_path):
    key = os.urandom(32)
    key_file = tmp_path / "mavlink-signing.key"
    key_file.write_text(key.hex() + "\n")
    os.chmod(key_file, 0o600)
    cfg = tmp_path / "relaxd.toml"
    cfg.write_text("[autopilot.signing]\nenabled = true\n"
                   f"key_file = \"{key_file}\"\nallow_unsigned_from_autopilot = false\n")
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{GCS_PORT}", source_system=255, source_component=190)
    sim = sim_factory(["sim", "--scenario", "empty", "--seed", "1", "--instance", str(INSTANCE),
                       "--gcs-port", str(GCS_PORT), "--json", "--out", "out", "--start", "command",
                       "--config", str(cfg)])
    texts = []
    end = time.time() + 60
    while time.time() < end and not any("MISSION_START" in t for t in texts):
        listen(gcs, 1.0, texts)
    assert any("MISSION_START" in t for t in texts), f"relaxd never said it waits: {texts}\n{sim.output()}"

    # Unsigned: no answer, however often.
    for _ in range(3):
        assert mission_start_acks(gcs, 1.5) == [], sim.output()

    # Signed with relaxd's key; the stand-in's own GCS link stays unsigned.
    gcs.setup_signing(key, sign_outgoing=True, link_id=1, allow_unsigned_callback=lambda mav, msg_id: True)
    acks = []
    for _ in range(5):
        acks = mission_start_acks(gcs, 1.5)
        if acks:
            break
    assert acks and acks[0] == mavutil.mavlink.MAV_RESULT_ACCEPTED, f"signed MISSION_START answered {acks}"

    deadline = time.time() + 150
    while time.time() < deadline and sim.proc.poll() is None:
        listen(gcs, 1.0, texts)
    code = sim.wait(60)
    out = sim.output()
    assert code is not None, f"relax sim did not end:\n{out}"
    result = json.loads(out.strip().splitlines()[-1])
    assert result["outcome"] == "reached", out
    assert result["relaxd_exit"] == 0, out
    log = (tmp_path / "out" / "relaxd-empty-seed1.log").read_text()
    assert "MAVLink signing on" in log, log
    assert "ignored COMMAND_LONG from system 255 component 190: unsigned" in log, log
    assert log.count("ignored COMMAND_LONG from system 255") == 1, "logged once per sender and reason"
