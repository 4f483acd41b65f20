//! Property tests of the MAVLink deframer: garbage never panics, valid frames survive garbage,
//! and a byte stream split anywhere decodes the same as in one piece.

use mavlink::MavHeader;
use mavlink::dialects::common::*;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use relax::autopilot::wire::{Deframer, WireError, encode};

type Decoded = Result<(MavHeader, MavMessage), WireError>;

fn config() -> Config {
    Config {
        cases: 128,
        // Deterministic: the same cases on every run.
        rng_seed: RngSeed::Fixed(0x5EED_0001),
        failure_persistence: None,
        ..Config::default()
    }
}

fn finite() -> impl Strategy<Value = f32> {
    -1.0e6f32..1.0e6f32
}

fn message() -> impl Strategy<Value = MavMessage> {
    prop_oneof![
        (any::<u32>(), any::<u8>(), any::<bool>()).prop_map(|(custom_mode, base, px4)| {
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: if px4 {
                    MavAutopilot::MAV_AUTOPILOT_PX4
                } else {
                    MavAutopilot::MAV_AUTOPILOT_INVALID
                },
                base_mode: MavModeFlag::from_bits_retain(base),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            })
        }),
        (
            any::<u32>(),
            finite(),
            finite(),
            finite(),
            finite(),
            finite(),
            finite()
        )
            .prop_map(|(t, x, y, z, vx, vy, vz)| {
                MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: t,
                    x,
                    y,
                    z,
                    vx,
                    vy,
                    vz,
                })
            }),
        (finite(), finite(), any::<u8>(), any::<u8>()).prop_map(|(p1, p7, target, conf)| {
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p1,
                param7: p7,
                command: MavCmd::MAV_CMD_DO_SET_MODE,
                target_system: target,
                target_component: 1,
                confirmation: conf,
                ..COMMAND_LONG_DATA::default()
            })
        }),
        ("[a-zA-Z0-9 ]{0,50}", any::<u16>(), any::<u8>()).prop_map(|(text, id, seq)| {
            MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                severity: MavSeverity::MAV_SEVERITY_INFO,
                text: text.as_str().into(),
                id,
                chunk_seq: seq,
            })
        }),
        (prop::collection::vec(any::<u16>(), 72), any::<u64>()).prop_map(|(d, t)| {
            let mut distances = [0u16; 72];
            distances.copy_from_slice(&d);
            MavMessage::OBSTACLE_DISTANCE(OBSTACLE_DISTANCE_DATA {
                time_usec: t,
                distances,
                min_distance: 20,
                max_distance: 1200,
                sensor_type: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
                increment: 5,
                increment_f: 5.0,
                angle_offset: 0.0,
                frame: MavFrame::MAV_FRAME_BODY_FRD,
            })
        }),
    ]
}

fn framed() -> impl Strategy<Value = (MavHeader, MavMessage)> {
    (1u32..=255, any::<u8>(), any::<u8>(), message()).prop_map(|(s, c, q, m)| {
        (
            MavHeader {
                system_id: s,
                component_id: c,
                sequence: q,
            },
            m,
        )
    })
}

fn drain(d: &mut Deframer, out: &mut Vec<Decoded>) {
    while let Some(r) = d.next() {
        out.push(r);
    }
}

/// Whether `want` appears in `got`'s successes, in order.
fn is_subsequence(want: &[(MavHeader, MavMessage)], got: &[Decoded]) -> bool {
    let mut it = got.iter().filter_map(|r| r.as_ref().ok());
    want.iter().all(|w| it.any(|g| g == w))
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn garbage_never_panics(bytes in prop::collection::vec(any::<u8>(), 0..3000),
                            chunk in 1usize..300) {
        let mut d = Deframer::new();
        let mut out = Vec::new();
        for c in bytes.chunks(chunk) {
            d.push(c);
            drain(&mut d, &mut out);
        }
        d.finish();
        drain(&mut d, &mut out);
        prop_assert_eq!(d.pending(), 0);
        let mut dg = Deframer::new();
        for c in bytes.chunks(chunk) {
            dg.push_datagram(c);
            drain(&mut dg, &mut out);
            prop_assert_eq!(dg.pending(), 0);
        }
    }

    #[test]
    fn frames_after_garbage_decode(garbage in prop::collection::vec(any::<u8>(), 0..600),
                                   frames in prop::collection::vec(framed(), 1..6)) {
        let mut bytes = garbage.clone();
        for (h, m) in &frames {
            encode(*h, m, &mut bytes);
        }
        let mut d = Deframer::new();
        d.push(&bytes);
        d.finish();
        let mut out = Vec::new();
        drain(&mut d, &mut out);
        prop_assert!(is_subsequence(&frames, &out), "frames lost after {} garbage bytes", garbage.len());
        prop_assert!(d.stats().frames >= frames.len() as u64);
    }

    #[test]
    fn garbage_between_frames_loses_none(frames in prop::collection::vec(framed(), 1..5),
                                         junk in prop::collection::vec(
                                             prop::collection::vec(any::<u8>(), 0..40), 5)) {
        let mut bytes = Vec::new();
        for (k, (h, m)) in frames.iter().enumerate() {
            bytes.extend_from_slice(&junk[k]);
            encode(*h, m, &mut bytes);
        }
        let mut d = Deframer::new();
        d.push_datagram(&bytes);
        let mut out = Vec::new();
        drain(&mut d, &mut out);
        prop_assert!(is_subsequence(&frames, &out));
    }

    #[test]
    fn split_anywhere_decodes_the_same(frames in prop::collection::vec(framed(), 1..4),
                                       junk in prop::collection::vec(any::<u8>(), 0..20)) {
        let mut bytes = junk.clone();
        for (h, m) in &frames {
            encode(*h, m, &mut bytes);
            bytes.extend_from_slice(&junk);
        }
        let whole = {
            let mut d = Deframer::new();
            let mut out = Vec::new();
            d.push(&bytes);
            d.finish();
            drain(&mut d, &mut out);
            out
        };
        prop_assert!(is_subsequence(&frames, &whole));
        for k in 0..=bytes.len() {
            let mut d = Deframer::new();
            let mut out = Vec::new();
            d.push(&bytes[..k]);
            drain(&mut d, &mut out);
            d.push(&bytes[k..]);
            drain(&mut d, &mut out);
            d.finish();
            drain(&mut d, &mut out);
            prop_assert_eq!(&out, &whole, "split at byte {}", k);
        }
    }
}

#[test]
fn real_frames_count_no_errors() {
    // A clean stream of many frames decodes with zero errors.
    let mut bytes = Vec::new();
    for s in 0..200u8 {
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: s,
        };
        let m = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: s as u32,
            x: s as f32,
            ..Default::default()
        });
        encode(h, &m, &mut bytes);
    }
    let mut d = Deframer::new();
    let mut out = Vec::new();
    for c in bytes.chunks(7) {
        d.push(c);
        drain(&mut d, &mut out);
    }
    assert_eq!(out.len(), 200);
    assert!(out.iter().all(Result::is_ok));
    assert_eq!(d.stats().errors(), 0);
    assert_eq!(d.stats().skipped_bytes, 0);
}

/// The composition the daemon uses: Link frames onto bytes, a scripted PX4 deframes them and
/// answers in bytes, which a Deframer hands back to the Link.
#[test]
fn link_talks_to_a_scripted_px4_through_bytes() {
    use relax::autopilot::{Command, CommandOutcome, Link, LinkEvent, LinkOptions};
    use relax::time::Timestamp;
    use std::time::Duration;

    let px4 = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let heartbeat = |armed: bool| {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0x0304_0000,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_retain(if armed { 157 } else { 29 }),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    };
    let mut link = Link::new(LinkOptions::default());
    let mut to_px4 = Deframer::new();
    let mut to_link = Deframer::new();
    let mut armed = false;
    let mut arm_id = None;
    let mut events = Vec::new();
    let mut ours_seen = 0;
    let mut now = Timestamp::ZERO;
    while now < Timestamp::from_secs_f64(3.0) {
        // PX4 side: 1 Hz heartbeat, answer what arrives.
        let mut reply = Vec::new();
        if now.as_micros().is_multiple_of(1_000_000) {
            encode(px4, &heartbeat(armed), &mut reply);
        }
        link.handle_timeout(now);
        let mut bytes = Vec::new();
        while link.poll_transmit_frame(&mut bytes) {}
        to_px4.push_datagram(&bytes);
        while let Some(r) = to_px4.next() {
            let (h, m) = r.expect("the link sends valid frames");
            assert_eq!((h.system_id, h.component_id), (1, 191));
            match m {
                MavMessage::HEARTBEAT(hb) => {
                    assert_eq!(hb.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                    ours_seen += 1;
                }
                MavMessage::COMMAND_LONG(c) => {
                    if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM {
                        armed = c.param1 == 1.0;
                    }
                    let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                        command: c.command,
                        result: MavResult::MAV_RESULT_ACCEPTED,
                        progress: 0,
                        result_param2: 0,
                        target_system: h.system_id as u8,
                        target_component: h.component_id,
                    });
                    encode(px4, &ack, &mut reply);
                }
                _ => {}
            }
        }
        to_link.push_datagram(&reply);
        while let Some(r) = to_link.next() {
            let (h, m) = r.expect("valid");
            link.handle_message(now, h, &m);
        }
        while let Some(e) = link.poll_event() {
            if e == (LinkEvent::Connected {
                system_id: 1,
                component_id: 1,
            }) {
                arm_id = Some(link.command(now, Command::Arm));
            }
            events.push(e);
        }
        now += Duration::from_millis(10);
    }
    let arm_id = arm_id.expect("connected");
    assert!(events.contains(&LinkEvent::CommandResult {
        id: arm_id,
        command: Command::Arm,
        result: CommandOutcome::Accepted
    }));
    assert!(events.contains(&LinkEvent::ArmedChanged(true)));
    assert!(link.vehicle().armed);
    assert!(
        (3..=5).contains(&ours_seen),
        "{ours_seen} heartbeats in 3 s"
    );
    assert_eq!(to_px4.stats().errors(), 0);
}
