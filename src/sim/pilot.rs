//! A scripted manual-mode pilot: a ground station flying the vehicle by stick, as a person with a
//! joystick in QGroundControl would, so that relax can map a survey it does not fly itself.
//!
//! Sans-IO, like the PX4 stand-in: the caller hands it PX4's messages from the GCS link
//! ([`Pilot::handle_message`]), optionally the true vehicle state ([`Pilot::observe`], a pilot
//! watching the drone), calls [`Pilot::handle_timeout`] when [`Pilot::poll_timeout`] says, and
//! sends what [`Pilot::poll_transmit`] yields (with [`Pilot::header`]) to PX4.
//!
//! The flight: MANUAL_CONTROL at `rate_hz` from the start (throttle down), DO_SET_MODE Position
//! and COMPONENT_ARM_DISARM (retried every second until acknowledged), a takeoff by throttle to
//! `altitude_m`, then each waypoint in turn by stick: a P controller on the position error,
//! saturated at `speed_m_s`, turned into stick deflections by inverting PX4's stick curve
//! (deadzone and expo, [`crate::sim::px4::stick_expo_deadzone`]) so that the commanded velocity
//! is what the pilot meant. At the last waypoint it centres the sticks (PX4 locks the position),
//! descends by throttle, and disarms once PX4 reports the vehicle on the ground.
//!
//! Frames: the plan and everything inside are in PX4's local frame, ENU (as the rest of relax);
//! NED appears only in the messages.

use crate::frames::{ned_to_enu, wrap_pi, yaw_ned_to_enu};
use crate::sim::px4::{NavMode, stick_expo_deadzone};
use crate::time::Timestamp;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::time::Duration;

/// The autopilot's component id (MAV_COMP_ID_AUTOPILOT1): the only one whose state the pilot
/// flies by.
pub const AUTOPILOT_COMPONENT: u8 = 1;

/// Where the pilot gets the vehicle's position and heading from.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PilotEyes {
    /// PX4's telemetry on the GCS link (LOCAL_POSITION_NED, ATTITUDE): what a ground station
    /// shows, i.e. PX4's estimate.
    Telemetry,
    /// The true state, handed in with [`Pilot::observe`] (a pilot watching the drone).
    Truth,
}

/// What the pilot knows of PX4's stick curve: enough to command a velocity, not a controller.
/// Defaults are PX4's (MAN_DEADZONE, MPC_XY_MAN_EXPO = MPC_Z_MAN_EXPO = MPC_YAW_EXPO) with
/// the stand-in's MPC_XY_VEL_MAX of 5 m/s as the full-stick speed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StickCurve {
    /// Deadzone, fraction of full deflection (MAN_DEADZONE).
    pub deadzone: f64,
    /// Expo of every axis (0 linear, 1 cubic).
    pub expo: f64,
    /// Horizontal speed at full stick, m/s (min(MPC_VEL_MANUAL, MPC_XY_VEL_MAX)).
    pub full_speed_m_s: f64,
    /// Climb rate at full throttle, m/s (MPC_Z_VEL_MAX_UP).
    pub full_climb_m_s: f64,
    /// Descent rate at zero throttle, m/s (MPC_Z_VEL_MAX_DN).
    pub full_descent_m_s: f64,
    /// Yaw rate at full yaw stick, degrees/s (MPC_MAN_Y_MAX).
    pub full_yaw_rate_deg_s: f64,
}

impl Default for StickCurve {
    fn default() -> Self {
        StickCurve {
            deadzone: 0.1,
            expo: 0.6,
            full_speed_m_s: 5.0,
            full_climb_m_s: 3.0,
            full_descent_m_s: 1.5,
            full_yaw_rate_deg_s: 150.0,
        }
    }
}

impl StickCurve {
    /// The stick deflection (-1..1) that PX4's curve turns into `out` (-1..1): the inverse of
    /// deadzone-then-expo, by bisection (the curve is monotonic). Outputs below 0.1 % of full
    /// scale are a centred stick.
    pub fn stick_for(&self, out: f64) -> f64 {
        let o = out.clamp(-1.0, 1.0);
        if o.abs() < 1e-3 {
            return 0.0;
        }
        let (mut lo, mut hi) = (self.deadzone.clamp(0.0, 0.99), 1.0);
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if stick_expo_deadzone(mid, self.expo, self.deadzone) < o.abs() {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        o.signum() * hi
    }
}

/// The scripted flight.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PilotPlan {
    /// The circuit, in PX4's local frame (ENU metres from the EKF origin, the takeoff point).
    pub waypoints: Vec<[f64; 2]>,
    /// Flight altitude above the takeoff point, metres (> 0).
    pub altitude_m: f64,
    /// Horizontal speed the pilot flies at most, m/s (> 0).
    pub speed_m_s: f64,
    /// Commanded velocity per metre of position error, 1/s (the P gain).
    pub gain_per_s: f64,
    /// A waypoint counts as reached within this distance, metres.
    pub accept_radius_m: f64,
    /// Altitude errors below this leave the throttle centred (PX4 holds the altitude), metres.
    pub altitude_deadband_m: f64,
    /// Climb rate commanded by the throttle on the way up, at most, m/s.
    pub climb_m_s: f64,
    /// Descent rate commanded for the landing, m/s (PX4's land detector wants > 0.275).
    pub descent_m_s: f64,
    /// Turn the nose into the direction of travel with the yaw stick (else hold the heading).
    pub face_travel: bool,
    /// Yaw rate the pilot commands at most when turning, degrees/s.
    pub yaw_rate_deg_s: f64,
    /// MANUAL_CONTROL rate, Hz (QGroundControl sends joystick input at 20-50 Hz).
    pub rate_hz: f64,
    /// Where the pilot's position comes from.
    pub eyes: PilotEyes,
    /// PX4's stick curve as the pilot knows it.
    pub sticks: StickCurve,
    /// The ground station's system id (255, QGroundControl's).
    pub sysid: u8,
    /// The ground station's component id (190, MAV_COMP_ID_MISSIONPLANNER, as QGroundControl).
    pub compid: u8,
    /// The autopilot's system id.
    pub target_system: u8,
}

impl Default for PilotPlan {
    fn default() -> Self {
        PilotPlan {
            waypoints: Vec::new(),
            altitude_m: 2.5,
            speed_m_s: 1.0,
            gain_per_s: 0.8,
            accept_radius_m: 0.5,
            altitude_deadband_m: 0.1,
            climb_m_s: 1.0,
            descent_m_s: 0.5,
            face_travel: false,
            yaw_rate_deg_s: 30.0,
            rate_hz: 25.0,
            eyes: PilotEyes::Telemetry,
            sticks: StickCurve::default(),
            sysid: 255,
            compid: 190,
            target_system: 1,
        }
    }
}

/// Where the pilot is in the flight.
#[derive(Clone, Debug, PartialEq)]
pub enum PilotPhase {
    /// Waiting for the autopilot's heartbeat and a position.
    WaitAutopilot,
    /// Asking for Position mode.
    SelectMode,
    /// Arming.
    Arm,
    /// Climbing by throttle.
    Climb,
    /// Flying to waypoint `leg` of the circuit.
    Circuit {
        /// Index into the plan's waypoints.
        leg: usize,
    },
    /// Descending by throttle at the last waypoint.
    Descend,
    /// On the ground: disarming.
    Disarm,
    /// Disarmed after the circuit.
    Done,
    /// The flight went wrong (why): sticks centred, throttle down, nothing else.
    Aborted(String),
}

/// What the pilot sees of the vehicle.
#[derive(Copy, Clone, Debug, Default)]
struct View {
    position: Option<Vector3<f64>>,
    yaw: f64,
}

/// The pilot. See the module doc.
pub struct Pilot {
    plan: PilotPlan,
    phase: PilotPhase,
    view: View,
    /// From PX4's HEARTBEAT: (armed, nav mode) as last reported.
    hb: Option<(bool, u32)>,
    landed: Option<MavLandedState>,
    armed_ack: bool,
    mode_ack: bool,
    next_stick: Timestamp,
    next_hb: Timestamp,
    next_command: Timestamp,
    out: VecDeque<MavMessage>,
    notes: Vec<(Timestamp, String)>,
    /// STATUSTEXT chunks joined into whole texts.
    texts: crate::autopilot::statustext::StatusTextAssembler,
    stick_period: Duration,
    was_flying: bool,
}

const COMMAND_RETRY: Duration = Duration::from_secs(1);

impl Pilot {
    /// A pilot for `plan`, on the ground with the transmitter on.
    pub fn new(plan: PilotPlan) -> Self {
        let hz = if plan.rate_hz.is_finite() && plan.rate_hz > 0.0 {
            plan.rate_hz.clamp(1.0, 200.0)
        } else {
            25.0
        };
        Pilot {
            plan,
            phase: PilotPhase::WaitAutopilot,
            view: View::default(),
            hb: None,
            landed: None,
            armed_ack: false,
            mode_ack: false,
            next_stick: Timestamp::ZERO,
            next_hb: Timestamp::ZERO,
            next_command: Timestamp::ZERO,
            out: VecDeque::new(),
            notes: Vec::new(),
            texts: Default::default(),
            stick_period: Duration::from_secs_f64(1.0 / hz),
            was_flying: false,
        }
    }

    /// The header to frame the pilot's messages with.
    pub fn header(&self) -> MavHeader {
        MavHeader {
            system_id: self.plan.sysid as u32,
            component_id: self.plan.compid,
            sequence: 0,
        }
    }

    /// The plan.
    pub fn plan(&self) -> &PilotPlan {
        &self.plan
    }

    /// Where the pilot is in the flight.
    pub fn phase(&self) -> &PilotPhase {
        &self.phase
    }

    /// Whether the flight is over (done or aborted) and the vehicle disarmed, as PX4 reports.
    pub fn finished(&self) -> bool {
        matches!(self.phase, PilotPhase::Done | PilotPhase::Aborted(_))
            && !self.hb.is_some_and(|(armed, _)| armed)
    }

    /// What happened (phase changes, PX4's STATUSTEXTs), with time, since the last call.
    pub fn drain_notes(&mut self) -> Vec<(Timestamp, String)> {
        std::mem::take(&mut self.notes)
    }

    /// The true vehicle state (PX4's local frame, ENU; heading CCW from east), used when the
    /// plan's eyes are [`PilotEyes::Truth`].
    pub fn observe(&mut self, position: Vector3<f64>, yaw: f64) {
        if self.plan.eyes == PilotEyes::Truth {
            self.view.position = Some(position);
            self.view.yaw = yaw;
        }
    }

    /// A message from PX4 on the GCS link.
    pub fn handle_message(&mut self, now: Timestamp, header: MavHeader, msg: &MavMessage) {
        if header.system_id != self.plan.target_system as u32 {
            return;
        }
        // PX4 forwards the companion's messages (same system, its own component) to the ground
        // station: relaxd's heartbeat says "disarmed" and is not the autopilot's state.
        if header.component_id != AUTOPILOT_COMPONENT {
            if let MavMessage::STATUSTEXT(t) = msg {
                let from = header.component_id;
                for (_, text) in self.texts.push((header.system_id.min(255) as u8, from), t) {
                    self.notes.push((now, format!("component {from}: {text}")));
                }
            }
            return;
        }
        let telemetry = self.plan.eyes == PilotEyes::Telemetry;
        match msg {
            MavMessage::HEARTBEAT(hb) if hb.mavtype != MavType::MAV_TYPE_GCS => {
                let armed = hb.base_mode.bits() & 128 != 0;
                self.hb = Some((armed, hb.custom_mode));
            }
            MavMessage::EXTENDED_SYS_STATE(s) => self.landed = Some(s.landed_state),
            MavMessage::LOCAL_POSITION_NED(p) if telemetry => {
                let ned = Vector3::new(p.x as f64, p.y as f64, p.z as f64);
                self.view.position = Some(ned_to_enu(ned));
            }
            MavMessage::ATTITUDE(a) if telemetry => {
                self.view.yaw = yaw_ned_to_enu(a.yaw as f64);
            }
            MavMessage::COMMAND_ACK(ack)
                if ack.target_system == self.plan.sysid
                    && ack.result == MavResult::MAV_RESULT_ACCEPTED =>
            {
                match ack.command {
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => self.armed_ack = true,
                    MavCmd::MAV_CMD_DO_SET_MODE => self.mode_ack = true,
                    _ => {}
                }
            }
            MavMessage::STATUSTEXT(t) => {
                let from = (header.system_id.min(255) as u8, header.component_id);
                for (_, text) in self.texts.push(from, t) {
                    self.notes.push((now, format!("PX4: {text}")));
                }
            }
            _ => {}
        }
    }

    /// When [`Pilot::handle_timeout`] must run next.
    pub fn poll_timeout(&self) -> Option<Timestamp> {
        Some(self.next_stick.min(self.next_hb))
    }

    /// The next message for PX4, if any.
    pub fn poll_transmit(&mut self) -> Option<MavMessage> {
        self.out.pop_front()
    }

    /// Runs the flight: phase changes, commands, and the stick stream.
    pub fn handle_timeout(&mut self, now: Timestamp) {
        if now >= self.next_hb {
            self.next_hb = now + Duration::from_secs(1);
            self.out.push_back(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_GCS,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
        }
        self.step_phase(now);
        if now >= self.next_stick {
            self.next_stick = (self.next_stick + self.stick_period).max(now);
            let sticks = self.sticks();
            self.out.push_back(MavMessage::MANUAL_CONTROL(sticks));
        }
    }

    fn set_phase(&mut self, now: Timestamp, phase: PilotPhase) {
        self.notes
            .push((now, format!("pilot: {:?} -> {:?}", self.phase, phase)));
        self.phase = phase;
    }

    fn armed(&self) -> bool {
        self.hb.is_some_and(|(a, _)| a)
    }

    fn command(&mut self, now: Timestamp, cmd: MavCmd, p: [f32; 3]) {
        if now < self.next_command {
            return;
        }
        self.next_command = now + COMMAND_RETRY;
        self.out
            .push_back(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p[0],
                param2: p[1],
                param3: p[2],
                command: cmd,
                target_system: self.plan.target_system,
                target_component: 1,
                ..Default::default()
            }));
    }

    fn step_phase(&mut self, now: Timestamp) {
        let position_mode = NavMode::Position.custom_mode();
        let flying = matches!(
            self.phase,
            PilotPhase::Climb | PilotPhase::Circuit { .. } | PilotPhase::Descend
        );
        if flying && self.was_flying {
            // Disarmed while descending is PX4's landing disarm, not a fault.
            if self.phase != PilotPhase::Descend && self.hb.is_some_and(|(armed, _)| !armed) {
                self.set_phase(now, PilotPhase::Aborted("disarmed in flight".into()));
                return;
            }
            if let Some((_, mode)) = self.hb
                && mode != position_mode
            {
                let why = format!("PX4 left Position mode (custom_mode {mode:#x})");
                self.set_phase(now, PilotPhase::Aborted(why));
                return;
            }
        }
        match self.phase.clone() {
            PilotPhase::WaitAutopilot => {
                if self.hb.is_some() && self.view.position.is_some() {
                    self.set_phase(now, PilotPhase::SelectMode);
                }
            }
            PilotPhase::SelectMode => {
                if self.mode_ack || self.hb.is_some_and(|(_, m)| m == position_mode) {
                    self.set_phase(now, PilotPhase::Arm);
                } else {
                    self.command(now, MavCmd::MAV_CMD_DO_SET_MODE, [1.0, 3.0, 0.0]);
                }
            }
            PilotPhase::Arm => {
                if self.armed_ack {
                    self.was_flying = false;
                    self.set_phase(now, PilotPhase::Climb);
                } else {
                    self.command(now, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0]);
                }
            }
            PilotPhase::Climb => {
                // The heartbeat that shows the arming may lag the ACK by up to a second.
                self.was_flying |= self.armed();
                let z = self.view.position.map_or(0.0, |p| p.z);
                if (z - self.plan.altitude_m).abs() < self.plan.altitude_deadband_m.max(0.05) {
                    let phase = if self.plan.waypoints.is_empty() {
                        PilotPhase::Descend
                    } else {
                        PilotPhase::Circuit { leg: 0 }
                    };
                    self.set_phase(now, phase);
                }
            }
            PilotPhase::Circuit { leg } => {
                let Some(p) = self.view.position else { return };
                let wp = self.plan.waypoints[leg];
                let err = Vector2::new(wp[0] - p.x, wp[1] - p.y);
                if err.norm() < self.plan.accept_radius_m {
                    let next = if leg + 1 < self.plan.waypoints.len() {
                        PilotPhase::Circuit { leg: leg + 1 }
                    } else {
                        PilotPhase::Descend
                    };
                    self.set_phase(now, next);
                }
            }
            PilotPhase::Descend => {
                if self.landed == Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND) || !self.armed()
                {
                    self.set_phase(now, PilotPhase::Disarm);
                }
            }
            PilotPhase::Disarm => {
                if !self.armed() {
                    self.set_phase(now, PilotPhase::Done);
                } else {
                    self.command(now, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0, 0.0, 0.0]);
                }
            }
            PilotPhase::Done | PilotPhase::Aborted(_) => {}
        }
    }

    /// Stick deflections for the phase: (forward, right, throttle -1..1, yaw right).
    fn stick_axes(&self) -> (f64, f64, f64, f64) {
        let curve = &self.plan.sticks;
        let down = (0.0, 0.0, -1.0, 0.0);
        let Some(p) = self.view.position else {
            return down;
        };
        // Throttle: a climb-rate command through PX4's curve; centred inside the deadband.
        let throttle_for = |vz: f64| {
            if vz >= 0.0 {
                curve.stick_for(vz / curve.full_climb_m_s.max(0.1))
            } else {
                curve.stick_for(vz / curve.full_descent_m_s.max(0.1))
            }
        };
        let hold_altitude = || {
            let e = self.plan.altitude_m - p.z;
            if e.abs() < self.plan.altitude_deadband_m {
                0.0
            } else {
                throttle_for((self.plan.gain_per_s * e).clamp(-0.5, 0.5))
            }
        };
        match &self.phase {
            PilotPhase::WaitAutopilot
            | PilotPhase::SelectMode
            | PilotPhase::Arm
            | PilotPhase::Disarm
            | PilotPhase::Done
            | PilotPhase::Aborted(_) => down,
            PilotPhase::Climb => {
                let e = self.plan.altitude_m - p.z;
                let vz =
                    (self.plan.gain_per_s * e).clamp(-self.plan.descent_m_s, self.plan.climb_m_s);
                // Well above the deadzone on the ground, so PX4 sees a takeoff.
                (0.0, 0.0, throttle_for(vz.max(0.3)), 0.0)
            }
            PilotPhase::Circuit { leg } => {
                let wp = self.plan.waypoints[*leg];
                let err = Vector2::new(wp[0] - p.x, wp[1] - p.y);
                let mut v = err * self.plan.gain_per_s;
                if v.norm() > self.plan.speed_m_s {
                    v *= self.plan.speed_m_s / v.norm();
                }
                let (s, c) = self.view.yaw.sin_cos();
                let full = curve.full_speed_m_s.max(0.1);
                let fwd = curve.stick_for((v.x * c + v.y * s) / full);
                let right = curve.stick_for((v.x * s - v.y * c) / full);
                let yaw = if self.plan.face_travel && err.norm() > 1.0 {
                    let e = wrap_pi(v.y.atan2(v.x) - self.view.yaw);
                    let max = self.plan.yaw_rate_deg_s.to_radians();
                    let rate = (2.0 * e).clamp(-max, max);
                    // Yaw stick right = clockwise = ENU heading decreasing.
                    if e.abs() < 0.05 {
                        0.0
                    } else {
                        curve.stick_for(-rate / curve.full_yaw_rate_deg_s.to_radians().max(0.1))
                    }
                } else {
                    0.0
                };
                (fwd, right, hold_altitude(), yaw)
            }
            PilotPhase::Descend => (0.0, 0.0, throttle_for(-self.plan.descent_m_s), 0.0),
        }
    }

    fn sticks(&self) -> MANUAL_CONTROL_DATA {
        let (fwd, right, throttle, yaw) = self.stick_axes();
        let axis = |v: f64| (v.clamp(-1.0, 1.0) * 1000.0).round() as i16;
        MANUAL_CONTROL_DATA {
            x: axis(fwd),
            y: axis(right),
            // PX4 reads z as 0..1000 with 500 at the centre.
            z: ((throttle.clamp(-1.0, 1.0) + 1.0) * 500.0).round() as i16,
            r: axis(yaw),
            buttons: 0,
            target: self.plan.target_system,
            ..Default::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stick_curve_inverse_round_trips() {
        let c = StickCurve::default();
        for o in [-1.0, -0.5, -0.02, 0.0, 0.002, 0.2, 0.7, 1.0] {
            let s = c.stick_for(o);
            let back = stick_expo_deadzone(s, c.expo, c.deadzone);
            assert!((back - o).abs() < 1e-6, "{o} -> {s} -> {back}");
            assert!(o == 0.0 || s.abs() > c.deadzone);
        }
    }

    fn px4(now: Timestamp, armed: bool, mode: NavMode) -> MavMessage {
        let _ = now;
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: mode.custom_mode(),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::from_bits_truncate(if armed { 128 | 81 } else { 81 }),
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn drain(p: &mut Pilot) -> Vec<MavMessage> {
        std::iter::from_fn(|| p.poll_transmit()).collect()
    }

    /// The first MANUAL_CONTROL the pilot has queued.
    fn sticks_sent(p: &mut Pilot) -> MANUAL_CONTROL_DATA {
        drain(p)
            .into_iter()
            .find_map(|m| match m {
                MavMessage::MANUAL_CONTROL(s) => Some(s),
                _ => None,
            })
            .expect("the pilot sent MANUAL_CONTROL")
    }

    #[test]
    fn sequence_mode_arm_climb_circuit_descend_disarm() {
        let h = MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        };
        let plan = PilotPlan {
            waypoints: vec![[4.0, 0.0]],
            eyes: PilotEyes::Truth,
            ..PilotPlan::default()
        };
        let mut p = Pilot::new(plan);
        let t = |s: f64| Timestamp::from_secs_f64(s);
        p.observe(Vector3::zeros(), 0.0);
        p.handle_message(t(0.0), h, &px4(t(0.0), false, NavMode::Hold));
        p.handle_timeout(t(0.0));
        p.handle_timeout(t(0.04));
        let out = drain(&mut p);
        // Sticks from the start, throttle down; then a mode request.
        let sticks = out.iter().find_map(|m| match m {
            MavMessage::MANUAL_CONTROL(s) => Some(s.clone()),
            _ => None,
        });
        assert_eq!(sticks.map(|s| (s.x, s.y, s.z, s.r)), Some((0, 0, 0, 0)));
        assert!(out.iter().any(|m| matches!(m, MavMessage::COMMAND_LONG(c)
            if c.command == MavCmd::MAV_CMD_DO_SET_MODE && c.param2 == 3.0)));
        p.handle_message(t(0.1), h, &px4(t(0.1), false, NavMode::Position));
        p.handle_timeout(t(0.1));
        p.handle_timeout(t(1.2));
        assert!(
            drain(&mut p)
                .iter()
                .any(|m| matches!(m, MavMessage::COMMAND_LONG(c)
            if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM && c.param1 == 1.0))
        );
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result: MavResult::MAV_RESULT_ACCEPTED,
            target_system: 255,
            target_component: 190,
            ..Default::default()
        });
        p.handle_message(t(1.3), h, &ack);
        p.handle_message(t(1.3), h, &px4(t(1.3), true, NavMode::Position));
        p.handle_timeout(t(1.3));
        assert_eq!(p.phase(), &PilotPhase::Climb);
        p.handle_timeout(t(1.4));
        let climb = sticks_sent(&mut p);
        assert!(
            climb.z > 600,
            "throttle above centre to take off: {climb:?}"
        );
        // At altitude: the first leg, east, with the nose east: forward stick only.
        p.observe(Vector3::new(0.0, 0.0, 2.5), 0.0);
        p.handle_timeout(t(2.0));
        assert_eq!(p.phase(), &PilotPhase::Circuit { leg: 0 });
        p.handle_timeout(t(2.1));
        let fly = sticks_sent(&mut p);
        assert!(fly.x > 100 && fly.y == 0 && fly.z == 500, "{fly:?}");
        // The same leg with the nose north: the east velocity is a right stick.
        p.observe(Vector3::new(0.0, 0.0, 2.5), std::f64::consts::FRAC_PI_2);
        p.handle_timeout(t(2.2));
        let fly = sticks_sent(&mut p);
        assert!(fly.y > 100 && fly.x.abs() <= 1, "{fly:?}");
        p.observe(Vector3::new(3.8, 0.0, 2.5), 0.0);
        p.handle_timeout(t(3.0));
        assert_eq!(p.phase(), &PilotPhase::Descend);
        // The companion's heartbeat, forwarded by PX4 (same system, component 191, never
        // armed), is not the autopilot's: still descending.
        let companion = MavHeader {
            component_id: 191,
            ..h
        };
        p.handle_message(t(3.05), companion, &px4(t(3.05), false, NavMode::Position));
        p.handle_timeout(t(3.05));
        assert_eq!(p.phase(), &PilotPhase::Descend);
        p.handle_timeout(t(3.1));
        let down = sticks_sent(&mut p);
        assert!(down.z < 400 && down.x == 0 && down.y == 0, "{down:?}");
        let landed = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: MavLandedState::MAV_LANDED_STATE_ON_GROUND,
        });
        p.handle_message(t(5.0), h, &landed);
        p.handle_timeout(t(5.0));
        p.handle_timeout(t(6.1));
        assert!(
            drain(&mut p)
                .iter()
                .any(|m| matches!(m, MavMessage::COMMAND_LONG(c)
            if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM && c.param1 == 0.0))
        );
        assert!(!p.finished());
        p.handle_message(t(6.2), h, &px4(t(6.2), false, NavMode::Position));
        p.handle_timeout(t(6.2));
        assert_eq!(p.phase(), &PilotPhase::Done);
        assert!(p.finished());
    }
}
