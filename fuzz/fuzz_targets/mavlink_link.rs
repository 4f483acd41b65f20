//! The MAVLink session driven by a script of decoded messages (any payload the mavlink crate
//! decodes, as the deframer hands them over once a checksum holds), timeouts, commands,
//! setpoints and status texts: no script panics, and every frame the session sends decodes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};
use nalgebra::Vector3;
use relax::autopilot::link::flight_mode_from_custom;
use relax::autopilot::{Command, Deframer, Link, LinkOptions};
use relax::msg::{Setpoint, Severity};
use relax::time::Timestamp;
use relax_fuzz::{Bytes, link as op};
use std::time::Duration;

const SEVERITIES: [Severity; 8] = [
    Severity::Emergency,
    Severity::Alert,
    Severity::Critical,
    Severity::Error,
    Severity::Warning,
    Severity::Notice,
    Severity::Info,
    Severity::Debug,
];

fn command(which: u8, x: f32, b: &mut Bytes) -> Command {
    match which % 9 {
        0 => Command::Arm,
        1 => Command::Disarm,
        2 => Command::ForceDisarm,
        3 => Command::SetMode(flight_mode_from_custom(b.u32())),
        4 => Command::Takeoff {
            altitude_m: (which & 0x80 != 0).then_some(x),
        },
        5 => Command::Land,
        6 => Command::ReturnToLaunch,
        7 => Command::SetMessageInterval {
            msg_id: b.u32(),
            hz: x,
        },
        _ => Command::RequestMessage(b.u32()),
    }
}

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes::new(data);
    let mut link = Link::new(LinkOptions::default());
    let mut now = Timestamp(0);
    let mut frames = Vec::new();
    while !b.is_empty() {
        match b.u8() % op::OPS {
            op::MESSAGE => {
                let header = MavHeader {
                    system_id: b.u8() as u32,
                    component_id: b.u8(),
                    sequence: 0,
                };
                let id = u32::from_le_bytes([b.u8(), b.u8(), b.u8(), 0]);
                let payload = b.chunk();
                if let Ok(msg) = MavMessage::parse(MavlinkVersion::V2, id, payload) {
                    link.handle_message(now, header, &msg);
                }
            }
            op::DEADLINE => {
                if let Some(t) = link.poll_timeout() {
                    now = now.max(t);
                }
                link.handle_timeout(now);
            }
            op::WAIT => {
                now += Duration::from_millis(b.u16() as u64);
                link.handle_timeout(now);
            }
            op::COMMAND => {
                let which = b.u8();
                let x = b.f32();
                let c = command(which, x, &mut b);
                link.command(now, c);
            }
            op::SETPOINT => {
                let kind = b.u8();
                let v = Vector3::new(b.f32() as f64, b.f32() as f64, b.f32() as f64);
                let yaw = b.f32() as f64;
                if kind & 2 != 0 {
                    link.clear_setpoint();
                } else if kind & 1 != 0 {
                    link.set_setpoint(now, Setpoint::Velocity { velocity: v, yaw });
                } else {
                    link.set_setpoint(now, Setpoint::Position { position: v, yaw });
                }
            }
            _ => {
                let severity = SEVERITIES[b.u8() as usize % SEVERITIES.len()];
                let text = String::from_utf8_lossy(b.chunk()).into_owned();
                link.status_text(severity, &text);
            }
        }
        frames.clear();
        while link.poll_transmit_frame(&mut frames) {}
        let mut d = Deframer::new();
        d.push_datagram(&frames);
        while let Some(r) = d.next() {
            if let Err(e) = r {
                panic!("the link sent a frame that does not decode: {e}");
            }
        }
        while link.poll_event().is_some() {}
        let _ = (
            link.connected(now),
            link.streaming(),
            link.vehicle(),
            link.home(),
        );
    }
});
