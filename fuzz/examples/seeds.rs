//! Writes the seed corpora under `fuzz/corpus/<target>/` from relax's own encoders and the
//! inputs its tests use (kept small: a few files per target). The files are committed, so this
//! is only needed when a format changes: from `fuzz/`, `cargo run --release --example seeds`.
//!
//! It links libFuzzer like the targets (the crate depends on libfuzzer-sys) and does its work in
//! the fuzzer's initialisation, so it also builds with the fuzz targets' flags and reuses their
//! build (see README.md).
#![no_main]

use mavlink::MavHeader;
use mavlink::dialects::common::*;
use relax::autopilot::wire;
use relax::lidar::codec::{
    CABINS, Cabin, Descriptor, DeviceInfo, ExpressCapsule, Health, HealthStatus, LidarConf,
    Request, SampleRate, ScanNode,
};
use relax::policy::onnx::{DenseOp, export_onnx_with};
use relax::policy::{ACTIONS, DenseLayer, LAYOUT_VERSION, ModelMeta, OBS_LEN, QNetwork};
use relax_fuzz::{deframer, lidar_session as ls, link};
use std::path::Path;

fn write(target: &str, name: &str, bytes: &[u8]) {
    let dir = Path::new("corpus").join(target);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(name), bytes).unwrap();
}

fn health(status: HealthStatus) -> Vec<u8> {
    let mut v = Vec::new();
    Health {
        status,
        error_code: if status == HealthStatus::Error {
            0x8001
        } else {
            0
        },
    }
    .encode(&mut v);
    v
}

fn replies() -> Vec<u8> {
    let mut v = health(HealthStatus::Good);
    DeviceInfo {
        model: 0x18,
        firmware: (1, 29),
        hardware: 7,
        serial: [7; 16],
    }
    .encode(&mut v);
    SampleRate {
        standard_us: 500,
        express_us: 250,
    }
    .encode(&mut v);
    v
}

/// `revs` revolutions of `per_rev` standard nodes.
fn nodes(per_rev: u16, revs: u16) -> Vec<u8> {
    let mut v = Vec::new();
    for rev in 0..revs {
        for k in 0..per_rev {
            ScanNode {
                start: k == 0,
                quality: 20 + rev as u8,
                angle_q6: (k as u32 * 360 * 64 / per_rev as u32) as u16,
                distance_q2: 4000 + 8 * k,
            }
            .encode(&mut v);
        }
    }
    v
}

fn capsules(n: u16) -> Vec<u8> {
    let mut v = Vec::new();
    for i in 0..n {
        let mut cabins = [Cabin::default(); CABINS];
        for (j, c) in cabins.iter_mut().enumerate() {
            c.distance_mm = [1000 + j as u16, 2000 + j as u16];
            c.d_theta_q3 = [j as u8, 3];
        }
        ExpressCapsule {
            start: i == 0,
            start_angle_q6: ((i as u32 * 32 * 64 * 360 / 720) % (360 * 64)) as u16,
            cabins,
        }
        .encode(&mut v);
    }
    v
}

fn lidar() {
    // lidar_codec: the first byte picks the read size.
    let mut v = vec![7];
    v.extend(replies());
    let mut conf = Vec::new();
    LidarConf {
        conf_type: 0x70,
        data: vec![1, 0, 0, 0],
    }
    .encode(&mut conf);
    v.extend(conf);
    write("lidar_codec", "replies", &v);
    let mut v = vec![0];
    Descriptor::SCAN.encode(&mut v);
    let mut n = nodes(20, 2);
    n.insert(13, 0xA5); // a stray byte: the stream must realign
    v.extend(n);
    write("lidar_codec", "scan", &v);
    let mut v = vec![63];
    Descriptor::EXPRESS.encode(&mut v);
    v.extend(capsules(3));
    write("lidar_codec", "express", &v);
    let mut v = vec![1];
    for r in [
        Request::Stop,
        Request::Reset,
        Request::GetHealth,
        Request::GetInfo,
        Request::GetSampleRate,
        Request::Scan,
        Request::ExpressScan {
            working_mode: 0,
            flags: 0,
            param: 0,
        },
        Request::SetMotorPwm(660),
    ] {
        v.extend(r.to_bytes());
    }
    write("lidar_codec", "requests", &v);

    // lidar_session: the whole start-up, then data, a stall and a restart.
    for (name, express) in [("standard", false), ("express", true)] {
        let mut s = vec![if express { ls::EXPRESS } else { 0 } | (2 << 1)];
        s.push(ls::DEADLINE); // settle over: GET_HEALTH
        ls::bytes(&mut s, &health(HealthStatus::Warning));
        ls::bytes(&mut s, &replies()[10..]); // info and sample rate
        let mut d = Vec::new();
        if express {
            Descriptor::EXPRESS.encode(&mut d);
        } else {
            Descriptor::SCAN.encode(&mut d);
        }
        ls::bytes(&mut s, &d);
        let data = if express { capsules(12) } else { nodes(45, 3) };
        for c in data.chunks(100) {
            s.extend([ls::WAIT, 25]);
            ls::bytes(&mut s, c);
        }
        s.push(ls::DEADLINE); // stall: restart
        s.push(ls::DEADLINE);
        ls::bytes(&mut s, &health(HealthStatus::Error));
        s.extend([ls::DEADLINE, ls::STOP, ls::START]);
        write("lidar_session", name, &s);
    }
}

fn hb() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0x0304_0000,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::from_bits_retain(29),
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    })
}

fn telemetry() -> Vec<MavMessage> {
    vec![
        hb(),
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: 1000,
            x: 1.0,
            y: 2.0,
            z: -3.0,
            vx: 0.5,
            vy: 0.0,
            vz: 0.0,
        }),
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 1000,
            roll: 0.01,
            pitch: -0.02,
            yaw: 1.5,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.1,
        }),
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
        }),
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result: MavResult::MAV_RESULT_ACCEPTED,
            ..Default::default()
        }),
        MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            altitude: 488_000,
            ..Default::default()
        }),
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 123_456_789,
            ..Default::default()
        }),
        MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity: MavSeverity::MAV_SEVERITY_WARNING,
            text: {
                let mut t = [0u8; 50];
                t[..12].copy_from_slice(b"Preflight OK");
                t.into()
            },
            ..Default::default()
        }),
    ]
}

/// (message id, MAVLink 2 payload) of a message, from relax's encoder.
fn id_payload(m: &MavMessage) -> (u32, Vec<u8>) {
    let mut f = Vec::new();
    let h = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    wire::encode(h, m, &mut f);
    let len = f[1] as usize;
    let id = u32::from_le_bytes([f[7], f[8], f[9], 0]);
    (id, f[10..10 + len].to_vec())
}

fn mavlink() {
    // mavlink_deframer: checksummed frames between raw bytes, as a stream and as datagrams.
    for (name, mode, flags) in [
        ("stream", 6 << 1, [0, deframer::V1, deframer::SIGNED]),
        ("datagrams", deframer::DATAGRAMS, [0, deframer::BAD_CRC, 0]),
    ] {
        let mut s = vec![mode];
        s.extend([deframer::RAW, 3, 0x11, 0xFD, 0x02]);
        for (i, m) in telemetry().iter().take(3).enumerate() {
            let (id, p) = id_payload(m);
            let f = flags[i];
            s.extend([deframer::FRAME, f, 1, 1, i as u8]);
            s.extend(&id.to_le_bytes()[..3]);
            s.push(p.len() as u8);
            s.extend(&p);
            if f & deframer::SIGNED != 0 {
                s.extend([1u8; 13]);
            }
        }
        write("mavlink_deframer", name, &s);
    }
    // One real stream of frames, as relax itself writes them.
    let mut s = vec![0];
    let mut raw = Vec::new();
    for (i, m) in telemetry().iter().enumerate() {
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: i as u8,
        };
        wire::encode(h, m, &mut raw);
    }
    for c in raw.chunks(255) {
        s.extend([deframer::RAW, c.len() as u8]);
        s.extend(c);
    }
    write("mavlink_deframer", "encoded", &s);

    // mavlink_link: PX4's side of a connection, an arm command and its ack, telemetry.
    let msg = |s: &mut Vec<u8>, m: &MavMessage| {
        let (id, p) = id_payload(m);
        s.extend([link::MESSAGE, 1, 1]);
        s.extend(&id.to_le_bytes()[..3]);
        s.push(p.len() as u8);
        s.extend(&p);
    };
    let mut s = Vec::new();
    let t = telemetry();
    msg(&mut s, &t[0]);
    s.push(link::DEADLINE);
    s.extend([link::COMMAND, 0, 0, 0, 0, 0]);
    s.push(link::DEADLINE);
    for m in &t[1..] {
        msg(&mut s, m);
    }
    s.push(link::SETPOINT);
    s.push(0);
    for v in [1.0f32, 2.0, 3.0, 0.5] {
        s.extend(v.to_le_bytes());
    }
    s.extend([link::WAIT, 0xF4, 0x01, link::DEADLINE]);
    s.extend([link::STATUSTEXT, 4, 5]);
    s.extend(b"hello");
    s.extend([link::WAIT, 0x10, 0x27]); // 10 s of silence: the autopilot is lost
    msg(&mut s, &t[0]);
    write("mavlink_link", "session", &s);
}

fn maps() {
    write(
        "map_yaml",
        "saved",
        b"image: map.pgm\nmode: trinary\nresolution: 0.05\norigin: [-10.0, -5.5, 0.0]\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n",
    );
    write(
        "map_yaml",
        "commented",
        b"---\n# map_server style\nimage: \"maps/a b.pgm\"  # quoted\nresolution: '0.1'\norigin: [ 1, 2.5, -0.5 ]\nnegate: true\nmode: raw\n",
    );
    write(
        "map_yaml",
        "bad_origin",
        b"image: m.pgm\nresolution: 0.05\norigin: [1, 2]\n",
    );
    write(
        "map_pgm",
        "p5",
        b"\x01P5\n# CREATOR: relax\n3 2\n255\n\xfe\xcd\x00\x00\xfe\xcd",
    );
    write(
        "map_pgm",
        "p2",
        b"\x02P2\n# comment\n4 2\n100\n0 50 100 20\n# row 2\n99 1 2 3\n",
    );
    write("map_pgm", "short", b"\x00P5 2 2 15 \x0f\x0f\x00");
}

fn texts() {
    let root = Path::new("..");
    let read = |p: &str| std::fs::read(root.join(p)).unwrap();
    write(
        "config_toml",
        "small",
        b"[lidar]\nport = \"/dev/rplidar\"\nmode = \"express\"\n\n[autopilot]\nconnection = \"udpin:0.0.0.0:14540\"\n\n[mission]\naltitude_m = 3.0\n",
    );
    write(
        "config_toml",
        "nested",
        b"[mapping.slam.loop_closure]\nmin_keyframe_gap = 15\n\n[mapping.slam.update]\nfree_stop_m = 0.1\n\n[policy]\nkind = \"onnx\"\nmodel = \"builtin:d3qn\"\n",
    );
    write(
        "config_toml",
        "invalid",
        b"[mission]\naltitude_m = 100.0\ntime_limit_s = -1\nalitude = 4\n",
    );
    write("scenario_toml", "empty", &read("sitl/empty.toml"));
    write("scenario_toml", "arena", &read("sitl/arena.toml"));
    write(
        "carmen_clf",
        "log",
        b"# CARMEN log\nPARAM robot_frontlaser_offset -0.04 1071078718.462495 merci 1071078718.462494\nODOM 1.0 2.0 0.5 0.1 0.0 0.0 10.250000 host 10.25\nFLASER 3 1.0 2.5 50.00 1.0 2.0 0.5 0.96 1.98 0.5 10.300001 host 10.3\nRLASER 1 1.0 0 0 0 0 0 0 1.0 host 1.0\n",
    );
    write(
        "carmen_clf",
        "stamps",
        b"FLASER 2 1 1 0 0 0 0 0 0 -0.5 h 0\nFLASER 1 3 0 0 0 0 0 0 151.1299999 h 0\nODOM 0 0 0\n",
    );
}

fn onnx() {
    // A small network keeps the seed, and every run on it, small.
    let layer = |inputs, outputs, relu, k: f32| DenseLayer {
        inputs,
        outputs,
        weights: (0..inputs * outputs)
            .map(|i| ((i as f32 * 0.37 + k).sin()) * 0.5)
            .collect(),
        bias: (0..outputs).map(|i| i as f32 * 0.01).collect(),
        relu,
    };
    let net = QNetwork {
        layout_version: LAYOUT_VERSION,
        layers: vec![layer(OBS_LEN, 4, true, 0.0), layer(4, ACTIONS, false, 1.0)],
    };
    let meta = ModelMeta {
        algorithm: "d3qn".into(),
        seed: Some(7),
        ..Default::default()
    };
    for (name, op) in [("gemm", DenseOp::Gemm), ("matmul_add", DenseOp::MatMulAdd)] {
        write(
            "onnx_model",
            name,
            &export_onnx_with(&net, &meta, op).unwrap(),
        );
    }
}

/// Ends the process once the seeds are written, before libFuzzer would start fuzzing.
fn done() {
    std::process::exit(0)
}

libfuzzer_sys::fuzz_target!(
    init: {
        lidar();
        mavlink();
        maps();
        texts();
        onnx();
        done();
    },
    |_data: &[u8]| {}
);
