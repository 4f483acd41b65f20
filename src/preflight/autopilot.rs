//! The PX4 part of the check, sans-IO: a [`Link`] (relaxd's own MAVLink session) that only
//! listens and reads. It waits up to `wait` for PX4's heartbeat; once heard it reads the
//! parameters of [`ParamCheck`], asks once each (MAV_CMD_REQUEST_MESSAGE) for
//! AUTOPILOT_VERSION, GPS_RAW_INT, GPS_GLOBAL_ORIGIN, HOME_POSITION and EXTENDED_SYS_STATE, and
//! listens for up to `wait` more (at least [`MIN_LISTEN`]) for the answers and the streams.
//!
//! The link is built without stream requests (`message_intervals` empty: no
//! SET_MESSAGE_INTERVAL, PX4's stream rates stay as they are) and never given a setpoint; the
//! only command it sends is REQUEST_MESSAGE.

use super::{AutopilotFacts, GlobalFacts, Heard, Version};
use crate::autopilot::params::{ParamCheck, ParamCheckOptions};
use crate::autopilot::{Command, CommandId, CommandOutcome, Link, LinkEvent, LinkOptions};
use crate::config::AutopilotConfig;
use crate::msg::FlightMode;
use crate::time::{Timestamp, earliest};
use mavlink::MavHeader;
use mavlink::MessageData;
use mavlink::dialects::common::*;
use std::time::Duration;

/// The shortest listening after the first heartbeat, so that the landed state and PX4's health
/// report have come even when every request is answered at once.
pub const MIN_LISTEN: Duration = Duration::from_secs(1);

/// PX4's check that nobody streams setpoints: always failing before relaxd runs, and cleared by
/// relaxd's own stream, so not reported.
const OFFBOARD_SIGNAL: &str = "check_modes_offboard_signal";

/// The messages asked for once PX4 is heard.
pub const REQUESTED: [u32; 5] = [
    AUTOPILOT_VERSION_DATA::ID,
    GPS_RAW_INT_DATA::ID,
    GPS_GLOBAL_ORIGIN_DATA::ID,
    HOME_POSITION_DATA::ID,
    EXTENDED_SYS_STATE_DATA::ID,
];

/// Collects what PX4 says.
#[derive(Debug)]
pub struct AutopilotCollector {
    link: Link,
    params: ParamCheck,
    connection: String,
    localization: bool,
    started: Timestamp,
    wait: Duration,
    heard_at: Option<Timestamp>,
    px4: bool,
    /// (message id, command, how it ended).
    requests: Vec<(u32, CommandId, Option<CommandOutcome>)>,
    version: Option<Version>,
    global: GlobalFacts,
}

impl AutopilotCollector {
    /// Starts listening at `now` on `cfg.connection`; `localization` is `localization.enabled`.
    pub fn new(now: Timestamp, cfg: &AutopilotConfig, localization: bool, wait: Duration) -> Self {
        let link = Link::new(LinkOptions {
            message_intervals: Vec::new(),
            ..cfg.link.clone()
        });
        let params = ParamCheck::new(
            ParamCheckOptions {
                read_timeout_s: wait.as_secs_f64(),
                ..cfg.params.clone()
            },
            localization,
            cfg.link.setpoint_liveness_s,
        );
        AutopilotCollector {
            link,
            params,
            connection: cfg.connection.clone(),
            localization,
            started: now,
            wait,
            heard_at: None,
            px4: false,
            requests: Vec::new(),
            version: None,
            global: GlobalFacts::default(),
        }
    }

    /// One message received at `now`.
    pub fn handle_message(&mut self, now: Timestamp, header: MavHeader, msg: &MavMessage) {
        self.link.handle_message(now, header, msg);
        let from_autopilot = self
            .link
            .autopilot_ids()
            .is_some_and(|(s, c)| header.system_id == s as u32 && header.component_id == c);
        if from_autopilot {
            match msg {
                MavMessage::HEARTBEAT(hb) => {
                    self.px4 = hb.autopilot == MavAutopilot::MAV_AUTOPILOT_PX4;
                }
                MavMessage::AUTOPILOT_VERSION(v) => {
                    self.version = Some(Version {
                        flight_sw: v.flight_sw_version,
                        custom: v.flight_custom_version,
                    });
                }
                MavMessage::GPS_RAW_INT(g) => {
                    self.global.gps = Some((g.fix_type as u8, g.satellites_visible));
                }
                MavMessage::GPS_GLOBAL_ORIGIN(_) => self.global.origin = true,
                MavMessage::GLOBAL_POSITION_INT(_) => self.global.global_position = true,
                MavMessage::HOME_POSITION(_) => self.global.home = true,
                _ => {}
            }
        }
        self.drain_events(now);
    }

    /// Timers (our heartbeat, resends); call when [`poll_timeout`](Self::poll_timeout) passes.
    pub fn handle_timeout(&mut self, now: Timestamp) {
        self.link.handle_timeout(now);
        self.drain_events(now);
    }

    fn drain_events(&mut self, now: Timestamp) {
        while let Some(ev) = self.link.poll_event() {
            match ev {
                LinkEvent::Connected { .. } if self.heard_at.is_none() => {
                    self.heard_at = Some(now);
                    self.params.start(now, &mut self.link);
                    for id in REQUESTED {
                        let cmd = self.link.command(now, Command::RequestMessage(id));
                        self.requests.push((id, cmd, None));
                    }
                }
                LinkEvent::Param { name, value } => self.params.on_value(&name, value),
                LinkEvent::ParamUnanswered { name } => self.params.on_unanswered(&name),
                LinkEvent::CommandResult { id, result, .. }
                    if result != CommandOutcome::InProgress =>
                {
                    if let Some(r) = self.requests.iter_mut().find(|r| r.1 == id) {
                        r.2 = Some(result);
                    }
                }
                _ => {}
            }
        }
    }

    /// Frames the next message to send onto `out`; false when there is none.
    pub fn poll_transmit_frame(&mut self, out: &mut Vec<u8>) -> bool {
        self.link.poll_transmit_frame(out)
    }

    /// When to call [`handle_timeout`](Self::handle_timeout) next (the end of the check at
    /// the latest).
    pub fn poll_timeout(&self) -> Option<Timestamp> {
        earliest(self.link.poll_timeout(), Some(self.deadline()))
    }

    /// When the check of PX4 ends at the latest: `wait` for the heartbeat, then `wait` more.
    pub fn deadline(&self) -> Timestamp {
        self.heard_at.unwrap_or(self.started) + self.wait
    }

    /// Whether PX4 has been waited for long enough at `now`: the deadline passed, or (after
    /// [`MIN_LISTEN`]) everything asked for has been answered and the streams have come.
    pub fn done(&self, now: Timestamp) -> bool {
        if now >= self.deadline() {
            return true;
        }
        let Some(heard) = self.heard_at else {
            return false;
        };
        let v = self.link.vehicle();
        let streams = v.attitude_at.is_some() && (v.position_at.is_some() || self.localization);
        now >= heard + MIN_LISTEN
            && self.params.done(now)
            && self.requests.iter().all(|r| r.2.is_some())
            && streams
    }

    /// The facts at `now`; `io_error` is why the transport failed, if it did.
    pub fn finish(mut self, now: Timestamp, io_error: Option<String>) -> AutopilotFacts {
        self.params.give_up();
        let heard = self
            .heard_at
            .zip(self.link.autopilot_ids())
            .map(|(at, ids)| {
                let v = self.link.vehicle();
                let version_request = self
                    .requests
                    .iter()
                    .find(|r| r.0 == AUTOPILOT_VERSION_DATA::ID)
                    .and_then(|r| r.2);
                Heard {
                    system_id: ids.0,
                    component_id: ids.1,
                    px4: self.px4,
                    after_s: at.secs_since(self.started),
                    mode: v.mode,
                    armed: v.armed,
                    landed: v.landed,
                    version: self.version,
                    version_request,
                    params: self.params.clone(),
                    local_position: v.position_at.is_some(),
                    attitude: v.attitude_at.is_some(),
                    global: self.global,
                    health: self
                        .link
                        .refusal_reason_except(Some(FlightMode::Offboard), &[OFFBOARD_SIGNAL]),
                    listened_s: now.secs_since(at),
                }
            });
        AutopilotFacts {
            connection: self.connection,
            open_error: None,
            heartbeat_wait_s: self.wait.as_secs_f64(),
            io_error,
            localization: self.localization,
            heard,
        }
    }

    /// The facts when the transport could not be opened.
    pub fn unopened(self, error: String) -> AutopilotFacts {
        AutopilotFacts {
            connection: self.connection,
            open_error: Some(error),
            heartbeat_wait_s: self.wait.as_secs_f64(),
            io_error: None,
            localization: self.localization,
            heard: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::autopilot::params::ParamValue;
    use crate::autopilot::wire::Deframer;

    const PX4: MavHeader = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };

    fn heartbeat(armed: bool) -> MavMessage {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: (4 << 16) | (3 << 24),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: base,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    /// Everything the collector sends, decoded.
    fn sent(c: &mut AutopilotCollector) -> Vec<MavMessage> {
        let mut out = Vec::new();
        while c.poll_transmit_frame(&mut out) {}
        let mut d = Deframer::default();
        d.push(&out);
        let mut msgs = Vec::new();
        while let Some(Ok((_, m))) = d.next() {
            msgs.push(m);
        }
        msgs
    }

    /// A scripted PX4: answers every parameter read and REQUEST_MESSAGE it can, streams
    /// ATTITUDE and LOCAL_POSITION_NED, and records what it was sent.
    fn fly(armed: bool, answer_params: bool) -> (AutopilotFacts, Vec<MavMessage>) {
        let wait = Duration::from_secs(5);
        let t0 = Timestamp::ZERO;
        let mut c = AutopilotCollector::new(t0, &AutopilotConfig::default(), false, wait);
        let mut all = Vec::new();
        let mut now = t0;
        let step = Duration::from_millis(50);
        while !c.done(now) {
            c.handle_timeout(now);
            if now.as_secs_f64() >= 0.3 {
                if (now.as_micros() / 50_000) % 20 == 6 {
                    c.handle_message(now, PX4, &heartbeat(armed));
                }
                c.handle_message(now, PX4, &MavMessage::ATTITUDE(ATTITUDE_DATA::default()));
                c.handle_message(
                    now,
                    PX4,
                    &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA::default()),
                );
            }
            for m in sent(&mut c) {
                let mut replies = Vec::new();
                match &m {
                    MavMessage::PARAM_REQUEST_READ(r) if answer_params => {
                        let name = r.param_id.to_str().unwrap_or("").to_string();
                        let value = match name.as_str() {
                            "COM_OF_LOSS_T" => ParamValue::Float(1.0),
                            "COM_OBL_RC_ACT" => ParamValue::Int(4),
                            "MAV_1_MODE" => ParamValue::Int(2),
                            "MAV_1_FORWARD" => ParamValue::Int(0),
                            _ => ParamValue::Int(102),
                        };
                        let (param_value, param_type) = value.to_wire();
                        replies.push(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                            param_value,
                            param_count: 1,
                            param_index: 0,
                            param_id: name.as_str().into(),
                            param_type,
                        }));
                    }
                    MavMessage::COMMAND_LONG(cmd) => {
                        let id = cmd.param1 as u32;
                        if id == AUTOPILOT_VERSION_DATA::ID {
                            replies.push(MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
                                flight_sw_version: 0x0110_00FF,
                                ..Default::default()
                            }));
                        }
                        if id == GPS_RAW_INT_DATA::ID {
                            replies.push(MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                                fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
                                satellites_visible: 11,
                                ..Default::default()
                            }));
                        }
                        replies.push(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                            command: cmd.command,
                            result: MavResult::MAV_RESULT_ACCEPTED,
                            ..Default::default()
                        }));
                    }
                    _ => {}
                }
                all.push(m);
                for r in replies {
                    c.handle_message(now, PX4, &r);
                }
            }
            now += step;
        }
        (c.finish(now, None), all)
    }

    /// Only our heartbeat, parameter reads, REQUEST_MESSAGE and the TIMESYNC and events
    /// protocols went out: no other command, no setpoint, no mode, no parameter write.
    fn assert_only_reads(sent: &[MavMessage]) {
        assert!(!sent.is_empty());
        for m in sent {
            match m {
                MavMessage::HEARTBEAT(_)
                | MavMessage::PARAM_REQUEST_READ(_)
                | MavMessage::TIMESYNC(_)
                | MavMessage::REQUEST_EVENT(_) => {}
                MavMessage::COMMAND_LONG(c) => {
                    assert_eq!(c.command, MavCmd::MAV_CMD_REQUEST_MESSAGE, "{c:?}")
                }
                other => panic!("the check sent {other:?}"),
            }
        }
    }

    #[test]
    fn reads_everything_and_sends_only_reads() {
        let (facts, sent) = fly(false, true);
        let h = facts.heard.as_ref().expect("heard");
        assert!(h.px4 && !h.armed);
        assert!((h.after_s - 0.3).abs() < 0.06, "{}", h.after_s);
        assert_eq!(h.version.map(|v| v.numbers()), Some((1, 16, 0)));
        assert_eq!(h.global.gps, Some((3, 11)));
        assert!(h.local_position && h.attitude);
        assert!(h.params.refusals().is_empty(), "{:?}", h.params.refusals());
        // Done early: everything answered, after the shortest listening.
        assert!(h.listened_s < 2.0, "{}", h.listened_s);
        assert_only_reads(&sent);
        let requested: Vec<u32> = sent
            .iter()
            .filter_map(|m| match m {
                MavMessage::COMMAND_LONG(c) => Some(c.param1 as u32),
                _ => None,
            })
            .collect();
        assert_eq!(requested, REQUESTED);
    }

    #[test]
    fn an_armed_vehicle_is_reported_and_commanded_nothing() {
        let (facts, sent) = fly(true, true);
        assert!(facts.heard.as_ref().expect("heard").armed);
        assert_only_reads(&sent);
    }

    #[test]
    fn unanswered_parameters_end_at_the_deadline() {
        let (facts, _) = fly(false, false);
        let h = facts.heard.expect("heard");
        // The required ones are refused, having never been answered.
        assert!(
            h.params
                .refusals()
                .iter()
                .any(|r| r.contains("COM_OF_LOSS_T could not be read")),
            "{:?}",
            h.params.refusals()
        );
        // The link gives a read up after its resends (four, a second apart).
        assert!(h.listened_s >= 3.9, "{}", h.listened_s);
    }

    #[test]
    fn no_heartbeat_ends_after_the_wait() {
        let wait = Duration::from_secs(5);
        let mut c =
            AutopilotCollector::new(Timestamp::ZERO, &AutopilotConfig::default(), false, wait);
        c.handle_timeout(Timestamp::ZERO);
        // A ground station's heartbeat is not PX4's.
        let gcs = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            ..Default::default()
        });
        c.handle_message(Timestamp::from_secs_f64(1.0), PX4, &gcs);
        assert!(!c.done(Timestamp::from_secs_f64(4.9)));
        assert_eq!(
            c.poll_timeout(),
            Some(Timestamp::ZERO + Duration::from_secs(1))
        );
        assert!(c.done(Timestamp::from_secs_f64(5.0)));
        let f = c.finish(Timestamp::from_secs_f64(5.0), None);
        assert!(f.heard.is_none());
        assert_eq!(f.connection, AutopilotConfig::default().connection);
        assert_eq!(f.heartbeat_wait_s, 5.0);
    }
}
