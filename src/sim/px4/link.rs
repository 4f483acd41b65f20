//! The two MAVLink links: their streams and rates, the GCS-heartbeat rule for STATUSTEXT,
//! MAVLink 2 signing, the dispatch of received messages and the order of what is sent.

use super::Px4;
use crate::frames::enu_to_ned;
use crate::time::Timestamp;
use mavlink::dialects::common::*;
use mavlink::{MavHeader, Message, MessageData};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// The two MAVLink links of PX4 SITL the stand-in serves.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum LinkId {
    /// The GCS link, mode Normal (PX4 udp 18570 -> 14550).
    Gcs,
    /// The API/offboard link, mode Onboard (PX4 udp 14580 -> 14540).
    Onboard,
}

impl LinkId {
    const ALL: [LinkId; 2] = [LinkId::Gcs, LinkId::Onboard];
    pub(super) fn index(self) -> usize {
        match self {
            LinkId::Gcs => 0,
            LinkId::Onboard => 1,
        }
    }
}

/// Streams the stand-in can generate (message ids).
const STREAM_IDS: [u32; 13] = [
    HEARTBEAT_DATA::ID,
    SYS_STATUS_DATA::ID,
    SYSTEM_TIME_DATA::ID,
    ATTITUDE_DATA::ID,
    ATTITUDE_QUATERNION_DATA::ID,
    LOCAL_POSITION_NED_DATA::ID,
    GLOBAL_POSITION_INT_DATA::ID,
    MISSION_CURRENT_DATA::ID,
    TIMESYNC_DATA::ID,
    BATTERY_STATUS_DATA::ID,
    HOME_POSITION_DATA::ID,
    EXTENDED_SYS_STATE_DATA::ID,
    ODOMETRY_DATA::ID,
];

/// PX4's default rate (Hz, 0 = off) of a stream on a link. With `sitl`, the Gcs link includes
/// the `mavlink stream -r 50` lines of SITL's px4-rc.mavlink (the boot configuration);
/// without, the mode's table (what SET_MESSAGE_INTERVAL with interval 0 restores).
fn default_rate(link: LinkId, id: u32, sitl: bool) -> f64 {
    match (link, id) {
        (_, HEARTBEAT_DATA::ID) => 1.0,
        (_, MISSION_CURRENT_DATA::ID) => 1.0,
        (LinkId::Gcs, SYS_STATUS_DATA::ID) => 1.0,
        (LinkId::Onboard, SYS_STATUS_DATA::ID) => 5.0,
        (LinkId::Onboard, SYSTEM_TIME_DATA::ID) => 1.0,
        (LinkId::Gcs, ATTITUDE_DATA::ID) => {
            if sitl {
                50.0
            } else {
                15.0
            }
        }
        (LinkId::Onboard, ATTITUDE_DATA::ID) => 100.0,
        (LinkId::Gcs, ATTITUDE_QUATERNION_DATA::ID) => {
            if sitl {
                50.0
            } else {
                10.0
            }
        }
        (LinkId::Onboard, ATTITUDE_QUATERNION_DATA::ID) => 50.0,
        (LinkId::Gcs, LOCAL_POSITION_NED_DATA::ID) => {
            if sitl {
                50.0
            } else {
                1.0
            }
        }
        (LinkId::Onboard, LOCAL_POSITION_NED_DATA::ID) => 30.0,
        (LinkId::Gcs, GLOBAL_POSITION_INT_DATA::ID) => {
            if sitl {
                50.0
            } else {
                5.0
            }
        }
        (LinkId::Onboard, GLOBAL_POSITION_INT_DATA::ID) => 50.0,
        (LinkId::Onboard, TIMESYNC_DATA::ID) => 10.0,
        (_, BATTERY_STATUS_DATA::ID) => 0.5,
        (_, HOME_POSITION_DATA::ID) => 0.5,
        (LinkId::Gcs, EXTENDED_SYS_STATE_DATA::ID) => 1.0,
        (LinkId::Onboard, EXTENDED_SYS_STATE_DATA::ID) => 5.0,
        (LinkId::Onboard, ODOMETRY_DATA::ID) => 30.0,
        _ => 0.0,
    }
}

fn interval_of(hz: f64) -> Option<u64> {
    (hz > 0.0).then(|| (1e6 / hz).round() as u64)
}

#[derive(Clone, Debug)]
struct Stream {
    id: u32,
    interval_us: Option<u64>,
    next: Timestamp,
}

const STATUSTEXT_QUEUE: usize = 8;
const GCS_HEARTBEAT_TIMEOUT_S: f64 = 2.5;
const STATUSTEXT_MAX_AGE_S: f64 = 5.0;

#[derive(Clone, Debug)]
pub(super) struct Link {
    pub(super) id: LinkId,
    streams: Vec<Stream>,
    pub(super) out: VecDeque<MavMessage>,
    status: VecDeque<(Timestamp, MavSeverity, String)>,
    gcs_heartbeat_at: Option<Timestamp>,
    pub(super) seen: Vec<(u32, u8)>,
    /// MAVLink 2 signing, once a SETUP_SIGNING arrived on this link.
    signing: Option<LinkSigning>,
}

/// A link's signing state: PX4's with MAV_SIGN_CFG on, for this link.
#[derive(Clone, Debug)]
struct LinkSigning {
    signer: crate::autopilot::signing::Signer,
    verifier: crate::autopilot::signing::Verifier,
    refused: u64,
}

/// Messages PX4 accepts unsigned on a signed link (`MavlinkSignControl`'s list).
const UNSIGNED_ACCEPTED: [u32; 3] = [
    109, // RADIO_STATUS
    246, // ADSB_VEHICLE
    247, // COLLISION
];

impl Link {
    pub(super) fn new(id: LinkId) -> Self {
        Link {
            id,
            streams: STREAM_IDS
                .iter()
                .map(|&mid| Stream {
                    id: mid,
                    interval_us: interval_of(default_rate(id, mid, true)),
                    next: Timestamp::ZERO,
                })
                .collect(),
            out: VecDeque::new(),
            status: VecDeque::new(),
            gcs_heartbeat_at: None,
            seen: Vec::new(),
            signing: None,
        }
    }

    fn gcs_connected(&self, now: Timestamp) -> bool {
        self.gcs_heartbeat_at
            .is_some_and(|t| now.secs_since(t) < GCS_HEARTBEAT_TIMEOUT_S)
    }
}

impl Px4 {
    /// Handles one received frame from `link`. Once the link has a key (SETUP_SIGNING), a frame
    /// that is not correctly signed with a fresh timestamp is dropped and counted, as PX4 drops
    /// it, unless it is one PX4 takes unsigned (RADIO_STATUS, ADSB_VEHICLE, COLLISION). Without
    /// a key it is [`Px4::handle_message`].
    pub fn handle_frame(
        &mut self,
        now: Timestamp,
        link: LinkId,
        frame: &crate::autopilot::wire::Frame<'_>,
    ) {
        if let Some(s) = &mut self.links[link.index()].signing
            && !s.verifier.check(frame.raw).valid()
            && !UNSIGNED_ACCEPTED.contains(&frame.message.message_id())
        {
            s.refused += 1;
            return;
        }
        self.handle_message(now, link, frame.header, &frame.message);
    }

    /// Frames `msg` for `link` onto `out`: MAVLink 2, signed when the link has a key.
    pub fn encode(&mut self, link: LinkId, header: MavHeader, msg: &MavMessage, out: &mut Vec<u8>) {
        match &mut self.links[link.index()].signing {
            Some(s) => {
                crate::autopilot::wire::encode_signed(header, msg, &mut s.signer, self.now, out)
            }
            None => crate::autopilot::wire::encode(header, msg, out),
        }
    }

    /// Whether `link` has a signing key, and how many frames it refused for their signature.
    pub fn signing(&self, link: LinkId) -> Option<u64> {
        self.links[link.index()].signing.as_ref().map(|s| s.refused)
    }

    /// SETUP_SIGNING for us: the key and the timestamp to sign from on this link, as PX4 stores
    /// them; an all-zero key with timestamp 0 switches signing off.
    fn setup_signing(&mut self, now: Timestamp, link: LinkId, ss: &SETUP_SIGNING_DATA) {
        use crate::autopilot::signing::{Signer, SigningEpoch, SigningKey, Verifier};
        let key = SigningKey::from_bytes(ss.secret_key);
        let l = &mut self.links[link.index()];
        if key.is_zero() && ss.initial_timestamp == 0 {
            l.signing = None;
            return;
        }
        let epoch =
            SigningEpoch::from_ticks(ss.initial_timestamp.saturating_sub(now.as_micros() / 10));
        l.signing = Some(LinkSigning {
            signer: Signer::new(key.clone(), link.index() as u8, epoch),
            verifier: Verifier::new(key),
            refused: 0,
        });
    }

    /// Handles one received message from `link` sent by `header`'s system/component.
    // Each arm checks its message's own addressing inside, as PX4's handlers do.
    #[allow(clippy::collapsible_match)]
    pub fn handle_message(
        &mut self,
        now: Timestamp,
        link: LinkId,
        header: MavHeader,
        msg: &MavMessage,
    ) {
        self.now = self.now.max(now);
        let src = (header.system_id, header.component_id);
        if src == (self.sysid as u32, self.compid) {
            return;
        }
        {
            let l = &mut self.links[link.index()];
            if !l.seen.contains(&src) {
                l.seen.push(src);
            }
        }
        match msg {
            MavMessage::HEARTBEAT(hb) => match hb.mavtype {
                MavType::MAV_TYPE_GCS => {
                    self.links[link.index()].gcs_heartbeat_at = Some(now);
                    self.gcs_hb_at = Some(now);
                    if self.gcs_lost {
                        self.gcs_lost = false;
                        self.statustext(
                            now,
                            MavSeverity::MAV_SEVERITY_INFO,
                            "GCS connection regained\t",
                        );
                    }
                }
                MavType::MAV_TYPE_ONBOARD_CONTROLLER => {
                    self.onboard_hb_at = Some(now);
                    if self.onboard_lost {
                        self.onboard_lost = false;
                        self.statustext(
                            now,
                            MavSeverity::MAV_SEVERITY_INFO,
                            "Onboard controller regained\t",
                        );
                    }
                }
                _ => {}
            },
            MavMessage::REQUEST_EVENT(r)
                if r.target_system as i32 == self.p.MAV_SYS_ID
                    && r.target_component as i32 == self.p.MAV_COMP_ID =>
            {
                let again = self.health.replay(r.first_sequence, r.last_sequence);
                self.links[link.index()].out.extend(again);
            }
            MavMessage::COMMAND_LONG(c) => {
                if !self.target_ok(c.target_system, c.target_component, c.command) {
                    return;
                }
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                let near_max = |v: f32| (v as f64 - i32::MAX as f64).abs() < 1.0;
                if near_max(c.param5) && near_max(c.param6) {
                    self.ack(link, src, c.command, MavResult::MAV_RESULT_DENIED, true);
                    return;
                }
                self.handle_command(now, link, src, c.command, params);
            }
            MavMessage::COMMAND_INT(c) => {
                if !self.target_ok(c.target_system, c.target_component, c.command) {
                    return;
                }
                if c.x == 0x7ff8_0000 && c.y == 0x7ff8_0000 {
                    self.ack(link, src, c.command, MavResult::MAV_RESULT_DENIED, true);
                    return;
                }
                let (p5, p6) = if c.x == i32::MAX && c.y == i32::MAX {
                    (f32::NAN, f32::NAN)
                } else {
                    ((c.x as f64 / 1e7) as f32, (c.y as f64 / 1e7) as f32)
                };
                let params = [c.param1, c.param2, c.param3, c.param4, p5, p6, c.z];
                self.handle_command(now, link, src, c.command, params);
            }
            MavMessage::SET_MODE(m) => {
                if m.target_system != 0 && m.target_system != self.sysid {
                    return;
                }
                let base = m.base_mode.bits() as f32;
                let main = ((m.custom_mode >> 16) & 0xff) as f32;
                let sub = ((m.custom_mode >> 24) & 0xff) as f32;
                if let Some(r) = self.cmd_set_mode(now, src, [base, main, sub]) {
                    self.ack(link, src, MavCmd::MAV_CMD_DO_SET_MODE, r, false);
                }
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                self.handle_setpoint(now, sp);
            }
            MavMessage::ODOMETRY(o) => self.handle_odometry(now, o),
            MavMessage::SETUP_SIGNING(ss)
                if ss.target_system == self.sysid
                    && (ss.target_component == 0 || ss.target_component == self.compid) =>
            {
                self.setup_signing(now, link, ss);
            }
            MavMessage::SET_GPS_GLOBAL_ORIGIN(g) => self.set_gps_global_origin(g),
            MavMessage::MANUAL_CONTROL(m) => self.manual_control(now, m),
            MavMessage::TIMESYNC(ts) => {
                if ts.tc1 != 0 && link == LinkId::Onboard {
                    self.timesync.on_reply(now.as_micros(), ts.tc1, ts.ts1);
                } else if ts.tc1 == 0 {
                    let reply = TIMESYNC_DATA {
                        tc1: (now.as_micros() * 1000) as i64,
                        ts1: ts.ts1,
                        ..Default::default()
                    };
                    self.links[link.index()]
                        .out
                        .push_back(MavMessage::TIMESYNC(reply));
                }
            }
            MavMessage::SYSTEM_TIME(st) => {
                let ours = self.unix_offset_us + now.as_micros() as i64;
                if st.time_unix_usec as i64 > ours + 60_000_000 {
                    self.unix_offset_us = st.time_unix_usec as i64 - now.as_micros() as i64;
                }
            }
            MavMessage::PING(ping) => {
                if ping.target_system == 0 && ping.target_component == 0 {
                    let reply = PING_DATA {
                        time_usec: ping.time_usec,
                        seq: ping.seq,
                        target_system: header.system_id.min(255) as u8,
                        target_component: header.component_id,
                    };
                    self.links[link.index()]
                        .out
                        .push_back(MavMessage::PING(reply));
                }
            }
            MavMessage::PARAM_REQUEST_LIST(r) => self.param_request_list(link, r),
            MavMessage::PARAM_REQUEST_READ(r) => self.param_request_read(link, r),
            MavMessage::PARAM_SET(s) => self.param_set(s),
            MavMessage::MISSION_REQUEST_LIST(r) => {
                if r.target_system == self.sysid
                    && [self.compid, 190, 0].contains(&r.target_component)
                {
                    let reply = MISSION_COUNT_DATA {
                        count: 0,
                        target_system: header.system_id.min(255) as u8,
                        target_component: header.component_id,
                        ..Default::default()
                    };
                    self.links[link.index()]
                        .out
                        .push_back(MavMessage::MISSION_COUNT(reply));
                }
            }
            MavMessage::MISSION_COUNT(c) => {
                if c.target_system == self.sysid
                    && [self.compid, 190, 0].contains(&c.target_component)
                {
                    // Uploads are not modelled: an empty one clears, any other is refused.
                    let result = if c.count == 0 {
                        MavMissionResult::MAV_MISSION_ACCEPTED
                    } else {
                        MavMissionResult::MAV_MISSION_UNSUPPORTED
                    };
                    self.mission_ack(link, header, result);
                }
            }
            MavMessage::MISSION_CLEAR_ALL(c) => {
                if c.target_system == self.sysid
                    && [self.compid, 190, 0].contains(&c.target_component)
                {
                    self.mission_ack(link, header, MavMissionResult::MAV_MISSION_ACCEPTED);
                }
            }
            _ => {}
        }
    }

    fn mission_ack(&mut self, link: LinkId, header: MavHeader, result: MavMissionResult) {
        let ack = MISSION_ACK_DATA {
            target_system: header.system_id.min(255) as u8,
            target_component: header.component_id,
            mavtype: result,
            ..Default::default()
        };
        self.links[link.index()]
            .out
            .push_back(MavMessage::MISSION_ACK(ack));
    }

    /// Queues a STATUSTEXT for every link (sent only while the link has a GCS heartbeat younger
    /// than 2.5 s; dropped when older than 5 s; at most 8 queued per link, as PX4's uORB queue).
    pub(super) fn statustext(&mut self, now: Timestamp, severity: MavSeverity, text: &str) {
        for l in &mut self.links {
            if l.status.len() >= STATUSTEXT_QUEUE {
                l.status.pop_front();
            }
            l.status.push_back((now, severity, text.to_string()));
        }
    }

    /// The next message to send, if one is due at `now`: replies first, then STATUSTEXTs, then
    /// streams. Call it until it returns `None`.
    pub fn poll_transmit(&mut self, now: Timestamp) -> Option<(LinkId, MavMessage)> {
        self.now = self.now.max(now);
        self.queue_ground_truth(now);
        for id in LinkId::ALL {
            if let Some(m) = self.links[id.index()].out.pop_front() {
                return Some((id, m));
            }
        }
        for id in LinkId::ALL {
            let l = &mut self.links[id.index()];
            if !l.gcs_connected(now) {
                continue;
            }
            while let Some((t, sev, text)) = l.status.pop_front() {
                if now.secs_since(t) > STATUSTEXT_MAX_AGE_S {
                    continue;
                }
                let mut parts = chunks(&text).into_iter();
                let first = parts.next().unwrap_or_default();
                for rest in parts {
                    l.out.push_back(statustext_msg(sev, &rest));
                }
                return Some((id, statustext_msg(sev, &first)));
            }
        }
        for id in LinkId::ALL {
            for si in 0..self.links[id.index()].streams.len() {
                let s = &self.links[id.index()].streams[si];
                let Some(interval) = s.interval_us else {
                    continue;
                };
                if s.next > now {
                    continue;
                }
                let msg_id = s.id;
                let mut next = s.next + std::time::Duration::from_micros(interval);
                if next <= now {
                    next = now + std::time::Duration::from_micros(interval);
                }
                self.links[id.index()].streams[si].next = next;
                if let Some(m) = self.build(now, id, msg_id) {
                    return Some((id, m));
                }
            }
        }
        None
    }

    /// When [`Px4::poll_transmit`] next has something to send (`None`: nothing scheduled).
    pub fn poll_timeout(&self) -> Option<Timestamp> {
        let mut t: Option<Timestamp> = None;
        for l in &self.links {
            if !l.out.is_empty() || (!l.status.is_empty() && l.gcs_connected(self.now)) {
                return Some(self.now);
            }
            for s in &l.streams {
                if s.interval_us.is_some() {
                    t = crate::time::earliest(t, Some(s.next));
                }
            }
        }
        if self.ground_truth.is_some() && self.sim.ground_truth_hz > 0.0 {
            t = crate::time::earliest(t, Some(self.gt_next));
        }
        t
    }

    fn queue_ground_truth(&mut self, now: Timestamp) {
        let Some(gt) = self.ground_truth else {
            return;
        };
        let Some(interval) = interval_of(self.sim.ground_truth_hz) else {
            return;
        };
        if now < self.gt_next {
            return;
        }
        self.gt_next = now + std::time::Duration::from_micros(interval);
        let ned = enu_to_ned(gt.position);
        let boot_ms = (now.as_micros() / 1000) as u32;
        let values = [
            ("gt_dist", gt.distance_to_target_m),
            ("gt_coll", gt.collisions as f64),
            ("gt_x", ned.x),
            ("gt_y", ned.y),
            ("gt_z", ned.z),
        ];
        for (name, value) in values {
            self.links[LinkId::Gcs.index()]
                .out
                .push_back(MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                    time_boot_ms: boot_ms,
                    value: value as f32,
                    name: name.into(),
                }));
        }
    }

    pub(super) fn set_message_interval(
        &mut self,
        now: Timestamp,
        link: LinkId,
        p: [f32; 7],
    ) -> MavResult {
        let nonzero = |v: f32| v.is_finite() && v != 0.0;
        let id = p[0].round() as i64;
        if nonzero(p[2]) || nonzero(p[3]) || nonzero(p[6]) || id == HEARTBEAT_DATA::ID as i64 {
            return MavResult::MAV_RESULT_FAILED;
        }
        let interval = p[1].round() as i64;
        let Some(s) = self.links[link.index()]
            .streams
            .iter_mut()
            .find(|s| s.id as i64 == id && s.id != MISSION_CURRENT_DATA::ID)
        else {
            return MavResult::MAV_RESULT_FAILED;
        };
        s.interval_us = match interval {
            i if i < 0 => None,
            0 => interval_of(default_rate(link, s.id, false)),
            i => Some(i as u64),
        };
        s.next = now;
        MavResult::MAV_RESULT_ACCEPTED
    }

    pub(super) fn message_interval(&self, link: LinkId, id: f32) -> MavMessage {
        let id = id.round() as i64;
        let interval_us = match self.links[link.index()]
            .streams
            .iter()
            .find(|s| s.id as i64 == id)
        {
            Some(s) => s.interval_us.map_or(-1, |i| i.min(i32::MAX as u64) as i32),
            None => 0,
        };
        MavMessage::MESSAGE_INTERVAL(MESSAGE_INTERVAL_DATA {
            interval_us,
            message_id: id.clamp(0, u16::MAX as i64) as u16,
        })
    }

    pub(super) fn request_message(
        &mut self,
        now: Timestamp,
        link: LinkId,
        id: f32,
        p2: f32,
    ) -> MavResult {
        let id = id.round() as i64;
        let msg = if id == MESSAGE_INTERVAL_DATA::ID as i64 {
            Some(self.message_interval(link, p2))
        } else if id < 0 || id > u32::MAX as i64 {
            None
        } else {
            self.build(now, link, id as u32)
        };
        match msg {
            Some(m) => {
                self.links[link.index()].out.push_back(m);
                MavResult::MAV_RESULT_ACCEPTED
            }
            None => MavResult::MAV_RESULT_DENIED,
        }
    }
}

pub(super) fn chunks(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    for ch in text.chars() {
        if cur.len() + ch.len_utf8() > 50 {
            out.push(std::mem::take(&mut cur));
        }
        cur.push(ch);
    }
    if !cur.is_empty() || out.is_empty() {
        out.push(cur);
    }
    out
}

pub(super) fn statustext_msg(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.into(),
        ..Default::default()
    })
}

/// The message id of a [`MavMessage`] (re-exported for the framing layer's convenience).
pub fn message_id(msg: &MavMessage) -> u32 {
    msg.message_id()
}
