//! The stand-in against a simulated vehicle: commands, modes, failsafes, streams, protocols.

use super::*;
use crate::frames::wrap_pi;
use crate::sim::estimator::DeadReckoning;
use crate::sim::vehicle::VehicleParams;
use mavlink::{Message, MessageData};
use std::f64::consts::FRAC_PI_2;
use std::time::Duration;

const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};
const COMPANION: MavHeader = MavHeader {
    system_id: 1,
    component_id: 191,
    sequence: 0,
};
const DT: Duration = Duration::from_millis(4);
const HOLD: u32 = 50_593_792;
const LAND: u32 = 100_925_440;
const TAKEOFF: u32 = 33_816_576;
const OFFBOARD: u32 = 393_216;

struct Sim {
    px4: Px4,
    veh: Vehicle,
    now: Timestamp,
    log: Vec<(Timestamp, LinkId, MavMessage)>,
    gcs_heartbeat: bool,
    companion_heartbeat: bool,
    setpoint: Option<SET_POSITION_TARGET_LOCAL_NED_DATA>,
    /// MANUAL_CONTROL sent on the GCS link at 25 Hz while set.
    sticks: Option<MANUAL_CONTROL_DATA>,
    /// External vision (ODOMETRY of the true position) sent at 25 Hz while set.
    vision: bool,
    steps: u64,
}

impl Sim {
    /// The ground station arms, then commands a takeoff to the default altitude.
    fn arm_and_take_off(&mut self) {
        self.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
        self.command(
            LinkId::Gcs,
            GCS,
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, NAN, NAN, NAN, NAN],
        );
    }

    /// The companion asks for Offboard, then arms.
    fn offboard_and_arm(&mut self) {
        self.command(
            LinkId::Onboard,
            COMPANION,
            MavCmd::MAV_CMD_DO_SET_MODE,
            SET_OFFBOARD,
        );
        self.command(
            LinkId::Onboard,
            COMPANION,
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            ARM,
        );
    }

    fn new(params: Px4Params) -> Self {
        Sim {
            px4: Px4::new(params),
            veh: Vehicle::new(VehicleParams::default(), Vector3::zeros(), 0.0),
            now: Timestamp::ZERO,
            log: Vec::new(),
            gcs_heartbeat: true,
            companion_heartbeat: true,
            setpoint: None,
            sticks: None,
            vision: false,
            steps: 0,
        }
    }

    fn drain(&mut self) {
        while let Some((l, m)) = self.px4.poll_transmit(self.now) {
            self.log.push((self.now, l, m));
        }
    }

    fn send(&mut self, link: LinkId, h: MavHeader, m: MavMessage) -> usize {
        let start = self.log.len();
        self.px4.handle_message(self.now, link, h, &m);
        self.drain();
        start
    }

    fn step(&mut self) {
        if self.steps.is_multiple_of(250) {
            if self.gcs_heartbeat {
                self.px4.handle_message(
                    self.now,
                    LinkId::Gcs,
                    GCS,
                    &heartbeat(MavType::MAV_TYPE_GCS),
                );
            }
            if self.companion_heartbeat {
                self.px4.handle_message(
                    self.now,
                    LinkId::Onboard,
                    COMPANION,
                    &heartbeat(MavType::MAV_TYPE_ONBOARD_CONTROLLER),
                );
            }
        }
        if self.steps.is_multiple_of(12)
            && let Some(sp) = self.setpoint.clone()
        {
            self.px4.handle_message(
                self.now,
                LinkId::Onboard,
                COMPANION,
                &MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp),
            );
        }
        if self.steps.is_multiple_of(10)
            && let Some(m) = self.sticks.clone()
        {
            self.px4
                .handle_message(self.now, LinkId::Gcs, GCS, &MavMessage::MANUAL_CONTROL(m));
        }
        if self.steps.is_multiple_of(10) && self.vision {
            let p = enu_to_ned(self.veh.position);
            let m = MavMessage::ODOMETRY(ODOMETRY_DATA {
                x: p.x as f32,
                y: p.y as f32,
                z: p.z as f32,
                frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                quality: 100,
                ..Default::default()
            });
            self.px4
                .handle_message(self.now, LinkId::Onboard, COMPANION, &m);
        }
        self.px4.update(self.now, &self.veh);
        let target = self.px4.control_target();
        self.veh.step(DT.as_secs_f64(), &target, self.px4.armed());
        self.drain();
        self.now += DT;
        self.steps += 1;
    }

    fn run(&mut self, secs: f64) {
        let n = (secs / DT.as_secs_f64()).round() as u64;
        for _ in 0..n {
            self.step();
        }
    }

    fn run_until(&mut self, max_secs: f64, f: impl Fn(&Sim) -> bool) -> bool {
        let n = (max_secs / DT.as_secs_f64()).round() as u64;
        for _ in 0..n {
            if f(self) {
                return true;
            }
            self.step();
        }
        f(self)
    }

    fn command(&mut self, link: LinkId, h: MavHeader, cmd: MavCmd, p: [f32; 7]) -> usize {
        let m = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command: cmd,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        });
        self.send(link, h, m)
    }

    fn acks(&self, since: usize, link: LinkId) -> Vec<(MavCmd, MavResult)> {
        self.log[since..]
            .iter()
            .filter(|(_, l, _)| *l == link)
            .filter_map(|(_, _, m)| match m {
                MavMessage::COMMAND_ACK(a) => Some((a.command, a.result)),
                _ => None,
            })
            .collect()
    }

    /// STATUSTEXTs, with 50-char chunks joined to their continuation.
    fn texts(&self, since: usize, link: LinkId) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        let mut open = false;
        for (_, l, m) in &self.log[since..] {
            if let (true, MavMessage::STATUSTEXT(t)) = (*l == link, m) {
                let piece = t.text.to_str().unwrap_or("").to_string();
                let full = piece.len() == 50;
                match out.last_mut() {
                    Some(last) if open => last.push_str(&piece),
                    _ => out.push(piece),
                }
                open = full;
            }
        }
        out
    }

    fn last_heartbeat(&self, link: LinkId) -> HEARTBEAT_DATA {
        self.log
            .iter()
            .rev()
            .find_map(|(_, l, m)| match m {
                MavMessage::HEARTBEAT(h) if *l == link => Some(h.clone()),
                _ => None,
            })
            .expect("a heartbeat was sent")
    }

    fn count(&self, since: usize, link: LinkId, id: u32) -> usize {
        self.log[since..]
            .iter()
            .filter(|(_, l, m)| *l == link && m.message_id() == id)
            .count()
    }

    fn landed_states(&self, since: usize) -> Vec<MavLandedState> {
        let mut out: Vec<MavLandedState> = Vec::new();
        for (_, l, m) in &self.log[since..] {
            if let (LinkId::Gcs, MavMessage::EXTENDED_SYS_STATE(e)) = (l, m)
                && out.last() != Some(&e.landed_state)
            {
                out.push(e.landed_state);
            }
        }
        out
    }
}

fn heartbeat(t: MavType) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: t,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn position_setpoint(north: f32, east: f32, down: f32) -> SET_POSITION_TARGET_LOCAL_NED_DATA {
    SET_POSITION_TARGET_LOCAL_NED_DATA {
        x: north,
        y: east,
        z: down,
        yaw: 0.0,
        type_mask: PositionTargetTypemask::from_bits_truncate(0x09F8),
        target_system: 1,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    }
}

fn velocity_setpoint(vn: f32, ve: f32, vd: f32) -> SET_POSITION_TARGET_LOCAL_NED_DATA {
    SET_POSITION_TARGET_LOCAL_NED_DATA {
        vx: vn,
        vy: ve,
        vz: vd,
        type_mask: PositionTargetTypemask::from_bits_truncate(0x0DC7),
        target_system: 1,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        ..Default::default()
    }
}

/// MANUAL_CONTROL with PX4's axes: x forward, y right, z throttle 0..1000, r yaw right.
fn sticks(x: i16, y: i16, z: i16, r: i16) -> MANUAL_CONTROL_DATA {
    MANUAL_CONTROL_DATA {
        x,
        y,
        z,
        r,
        target: 1,
        ..Default::default()
    }
}

const POSCTL: u32 = 0x0003_0000;
const RTL: u32 = 84_148_224;
const SET_POSCTL: [f32; 7] = [1.0, 3.0, 0.0, 0.0, 0.0, 0.0, 0.0];

#[test]
fn manual_control_selects_position_and_arming_needs_it_and_low_throttle() {
    // GIVEN no manual control: Position can be selected while disarmed but not armed
    let mut sim = Sim::new(Px4Params::default());
    sim.run(2.5);
    let i = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_DO_SET_MODE, SET_POSCTL);
    assert_eq!(
        sim.acks(i, LinkId::Gcs),
        vec![(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED); 2],
        "ACKed twice, as PX4 v1.16.0 does"
    );
    let i = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    assert_eq!(
        sim.acks(i, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert_eq!(
        sim.texts(i, LinkId::Gcs),
        vec!["Arming denied: Resolve system health failures first\t"]
    );

    // GIVEN a fresh boot with a joystick: its first input turns the boot Hold into Position
    let mut sim = Sim::new(Px4Params::default());
    sim.sticks = Some(sticks(0, 0, 1000, 0));
    sim.run(2.5);
    let hb = sim.last_heartbeat(LinkId::Gcs);
    assert_eq!((hb.custom_mode, hb.base_mode.bits()), (POSCTL, 81));
    // WHEN arming with the throttle up THEN PX4 refuses
    let i = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    assert_eq!(
        sim.acks(i, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert_eq!(
        sim.texts(i, LinkId::Gcs),
        vec!["Arming denied: throttle above center\t"]
    );
    // WHEN the throttle is down THEN it arms, in Position, motors idle on the ground
    sim.sticks = Some(sticks(0, 0, 0, 0));
    sim.run(0.1);
    let i = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    assert_eq!(
        sim.acks(i, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_ACCEPTED
    );
    sim.run(1.5);
    assert!(sim.px4.armed());
    assert_eq!(sim.px4.control_target(), ControlTarget::Idle);
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).base_mode.bits(), 209);
}

#[test]
fn position_mode_flies_by_stick_holds_turns_and_lands() {
    let mut sim = Sim::new(Px4Params::default());
    sim.sticks = Some(sticks(0, 0, 0, 0));
    sim.run(2.5);
    sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    let i = sim.log.len();
    // Full throttle: takeoff through spool-up and ramp, then climb at MPC_Z_VEL_MAX_UP.
    sim.sticks = Some(sticks(0, 0, 1000, 0));
    assert!(sim.run_until(10.0, |s| s.veh.position.z > 2.0));
    assert!(
        sim.texts(i, LinkId::Gcs)
            .contains(&"Takeoff detected\t".to_string())
    );
    sim.run(1.5);
    assert!(
        (sim.veh.velocity.z - 3.0).abs() < 0.1,
        "{:?}",
        sim.veh.velocity
    );
    // Centred throttle: the altitude is locked.
    sim.sticks = Some(sticks(0, 0, 500, 0));
    sim.run(3.0);
    let z = sim.veh.position.z;
    sim.run(3.0);
    assert!(
        (sim.veh.position.z - z).abs() < 0.02,
        "{} {z}",
        sim.veh.position.z
    );
    // Half forward stick, nose east: 0.2305 * min(MPC_VEL_MANUAL, MPC_XY_VEL_MAX) east.
    sim.sticks = Some(sticks(500, 0, 500, 0));
    sim.run(6.0);
    let v = sim.veh.velocity;
    assert!(
        (v.x - 0.2305 * 5.0).abs() < 0.03 && v.y.abs() < 0.01,
        "{v:?}"
    );
    // Full right stick with the nose east: south at the speed limit.
    sim.sticks = Some(sticks(0, 1000, 500, 0));
    sim.run(6.0);
    let v = sim.veh.velocity;
    assert!(v.x.abs() < 0.05 && (v.y + 5.0).abs() < 0.05, "{v:?}");
    // Centred sticks: brake, then hold the position.
    sim.sticks = Some(sticks(0, 0, 500, 0));
    sim.run(6.0);
    let p = sim.veh.position;
    sim.run(3.0);
    assert!(
        (sim.veh.position - p).norm() < 0.02,
        "{:?} {p:?}",
        sim.veh.position
    );
    // Yaw stick 0.3 right: clockwise at 0.0955 * MPC_MAN_Y_MAX = 14.3 deg/s.
    sim.sticks = Some(sticks(0, 0, 500, 300));
    sim.run(1.0);
    let y0 = sim.veh.yaw;
    sim.run(2.0);
    let rate = wrap_pi(sim.veh.yaw - y0).to_degrees() / 2.0;
    assert!((rate + 14.33).abs() < 0.3, "{rate}");
    assert!((sim.veh.position - p).norm() < 0.05);
    // Throttle down: descend at MPC_Z_VEL_MAX_DN, land, disarm by landing.
    let i = sim.log.len();
    sim.sticks = Some(sticks(0, 0, 0, 0));
    sim.run(1.0);
    assert!(
        (sim.veh.velocity.z + 1.5).abs() < 0.05,
        "{:?}",
        sim.veh.velocity
    );
    assert!(sim.run_until(15.0, |s| !s.px4.armed()));
    assert!(!sim.veh.crashed);
    let texts = sim.texts(i, LinkId::Gcs);
    assert!(
        texts.contains(&"Landing detected\t".to_string()),
        "{texts:?}"
    );
    assert!(
        texts.contains(&"Disarmed by landing\t".to_string()),
        "{texts:?}"
    );
    assert_eq!(sim.px4.nav_mode(), NavMode::Position);
}

#[test]
fn manual_control_loss_fails_safe_by_nav_rcl_act() {
    for (act, mode) in [(2, RTL), (3, LAND)] {
        let mut sim = Sim::new(Px4Params {
            NAV_RCL_ACT: act,
            ..Px4Params::default()
        });
        sim.sticks = Some(sticks(0, 0, 0, 0));
        sim.run(2.5);
        sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
        sim.sticks = Some(sticks(0, 0, 1000, 0));
        assert!(sim.run_until(10.0, |s| s.veh.position.z > 2.0));
        sim.sticks = Some(sticks(0, 0, 500, 0));
        sim.run(2.0);
        // WHEN the joystick goes quiet for COM_RC_LOSS_T
        let i = sim.log.len();
        sim.sticks = None;
        sim.run(0.45);
        assert_eq!(sim.px4.nav_mode(), NavMode::Position);
        sim.run(0.2);
        // THEN PX4 says so and takes the NAV_RCL_ACT action
        let texts = sim.texts(i, LinkId::Gcs);
        assert_eq!(
            texts[..2],
            ["Manual control lost\t", "Failsafe activated\t"],
            "act {act}"
        );
        sim.run(1.0);
        let hb = sim.last_heartbeat(LinkId::Gcs);
        assert_eq!(hb.custom_mode, mode, "act {act}");
        assert_eq!(hb.system_status, MavState::MAV_STATE_CRITICAL);
        // AND the joystick coming back is reported, the failsafe stays until a mode change
        let i = sim.log.len();
        sim.sticks = Some(sticks(0, 0, 500, 0));
        sim.run(0.5);
        assert!(
            sim.texts(i, LinkId::Gcs)
                .contains(&"Manual control regained\t".to_string())
        );
        assert!(sim.px4.failsafe());
        let i = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_DO_SET_MODE, SET_POSCTL);
        assert_eq!(
            sim.acks(i, LinkId::Gcs)[0].1,
            MavResult::MAV_RESULT_ACCEPTED
        );
        assert!(!sim.px4.failsafe());
    }
}

#[test]
fn offboard_loss_with_manual_control_falls_back_to_position() {
    let mut sim = Sim::new(Px4Params {
        COM_OBL_RC_ACT: 0,
        ..Px4Params::default()
    });
    sim.sticks = Some(sticks(0, 0, 500, 0));
    sim.setpoint = Some(position_setpoint(0.0, 0.0, -2.5));
    sim.run(2.5);
    sim.offboard_and_arm();
    assert!(sim.run_until(15.0, |s| s.veh.position.z > 2.3));
    sim.setpoint = None;
    sim.run(2.5);
    assert_eq!(sim.px4.nav_mode(), NavMode::Position);
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).custom_mode, POSCTL);
    // Centred sticks hold it in the air.
    sim.run(3.0);
    assert!((sim.veh.position.z - 2.5).abs() < 0.3);
}

const NAN: f32 = f32::NAN;
const ARM: [f32; 7] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
const SET_OFFBOARD: [f32; 7] = [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0];

#[test]
fn heartbeat_content_and_default_rates() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(0.5);
    let hb = sim.last_heartbeat(LinkId::Onboard);
    assert_eq!(hb.custom_mode, HOLD);
    assert_eq!(hb.base_mode.bits(), 29);
    assert_eq!(hb.mavtype, MavType::MAV_TYPE_QUADROTOR);
    assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
    assert_eq!(hb.mavlink_version, 3);
    assert_eq!(hb.system_status, MavState::MAV_STATE_UNINIT);
    // No local position before the estimator is aligned (PX4 sends it only while valid).
    assert_eq!(
        sim.count(0, LinkId::Onboard, LOCAL_POSITION_NED_DATA::ID),
        0
    );
    sim.run(2.0);
    assert!(sim.px4.local_position_valid());
    let start = sim.log.len();
    sim.run(10.0);
    assert_eq!(
        sim.last_heartbeat(LinkId::Gcs).system_status,
        MavState::MAV_STATE_STANDBY
    );
    let rate = |id: u32, link: LinkId| sim.count(start, link, id) as f64 / 10.0;
    assert!((rate(HEARTBEAT_DATA::ID, LinkId::Gcs) - 1.0).abs() <= 0.1);
    assert!((rate(HEARTBEAT_DATA::ID, LinkId::Onboard) - 1.0).abs() <= 0.1);
    assert!((rate(ATTITUDE_DATA::ID, LinkId::Onboard) - 100.0).abs() <= 1.0);
    assert!((rate(ATTITUDE_DATA::ID, LinkId::Gcs) - 50.0).abs() <= 1.0);
    assert!((rate(LOCAL_POSITION_NED_DATA::ID, LinkId::Onboard) - 30.0).abs() <= 0.5);
    assert!((rate(ODOMETRY_DATA::ID, LinkId::Onboard) - 30.0).abs() <= 0.5);
    assert!((rate(TIMESYNC_DATA::ID, LinkId::Onboard) - 10.0).abs() <= 0.2);
    assert!((rate(EXTENDED_SYS_STATE_DATA::ID, LinkId::Onboard) - 5.0).abs() <= 0.2);
    assert!((rate(SYS_STATUS_DATA::ID, LinkId::Gcs) - 1.0).abs() <= 0.1);
    assert!((rate(MISSION_CURRENT_DATA::ID, LinkId::Gcs) - 1.0).abs() <= 0.1);
    assert!((rate(HOME_POSITION_DATA::ID, LinkId::Gcs) - 0.5).abs() <= 0.1);
    assert_eq!(rate(ODOMETRY_DATA::ID, LinkId::Gcs), 0.0);
    assert_eq!(rate(TIMESYNC_DATA::ID, LinkId::Gcs), 0.0);
    assert_eq!(rate(SYSTEM_TIME_DATA::ID, LinkId::Gcs), 0.0);
    assert!(rate(SYSTEM_TIME_DATA::ID, LinkId::Onboard) > 0.9);
    // Nothing is left overdue from before the last poll.
    assert!(sim.px4.poll_timeout().is_some_and(|t| t > sim.now - DT));
}

#[test]
fn arm_takeoff_hold_land_disarm_sequence() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    let s = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    assert_eq!(
        sim.acks(s, LinkId::Gcs),
        vec![(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED
        )]
    );
    sim.run(1.1);
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).base_mode.bits(), 157);
    let t = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_NAV_TAKEOFF,
        [0.0, 0.0, 0.0, NAN, NAN, NAN, NAN],
    );
    assert_eq!(
        sim.acks(t, LinkId::Gcs),
        vec![(MavCmd::MAV_CMD_NAV_TAKEOFF, MavResult::MAV_RESULT_ACCEPTED)]
    );
    assert_eq!(sim.px4.nav_mode(), NavMode::Takeoff);
    sim.run(1.0);
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).custom_mode, TAKEOFF);
    assert!(sim.run_until(10.0, |s| s.px4.nav_mode() == NavMode::Hold));
    sim.run(6.0);
    assert!(
        (sim.veh.position.z - 2.5).abs() < 0.1,
        "{}",
        sim.veh.position.z
    );
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).custom_mode, HOLD);
    let l = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]);
    assert_eq!(
        sim.acks(l, LinkId::Gcs),
        vec![(MavCmd::MAV_CMD_NAV_LAND, MavResult::MAV_RESULT_ACCEPTED)]
    );
    assert!(sim.run_until(15.0, |s| !s.px4.armed()));
    let disarm_at = sim.now;
    sim.run(1.5);
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).custom_mode, HOLD);
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).base_mode.bits(), 29);
    assert_eq!(
        sim.texts(s, LinkId::Gcs),
        vec![
            "Armed by external command\t",
            "Using default takeoff altitude: 2.5 m\t",
            "Takeoff detected\t",
            "Landing at current position\t",
            "Landing detected\t",
            "Disarmed by landing\t",
        ]
    );
    // The landing disarm comes COM_DISARM_LAND after "Landing detected".
    let landed_at = sim
        .log
        .iter()
        .find(|(_, _, m)| matches!(m, MavMessage::STATUSTEXT(t) if t.text.to_str() == Ok("Landing detected\t")))
        .map(|(t, _, _)| *t)
        .expect("landing detected");
    assert!((disarm_at.secs_since(landed_at) - 2.0).abs() < 0.05);
    use MavLandedState::*;
    assert_eq!(
        sim.landed_states(0),
        vec![
            MAV_LANDED_STATE_ON_GROUND,
            MAV_LANDED_STATE_TAKEOFF,
            MAV_LANDED_STATE_IN_AIR,
            MAV_LANDED_STATE_LANDING,
            MAV_LANDED_STATE_ON_GROUND,
        ]
    );
    // STATUSTEXT never reaches the companion's link: no GCS heartbeat there.
    assert!(sim.texts(0, LinkId::Onboard).is_empty());
}

#[test]
fn without_gps_a_vehicle_that_lost_vision_still_lands_and_disarms() {
    // GIVEN PX4 on external vision alone, with an accelerometer bias that walks fast enough
    // that the dead-reckoned velocity passes LNDMC_XY_VEL_MAX soon after vision is lost
    let params = Px4Params {
        EKF2_GPS_CTRL: 0,
        EKF2_EV_CTRL: 1,
        ..Px4Params::default()
    };
    let sim_opts = Px4Sim {
        dead_reckoning: DeadReckoning {
            accel_bias_walk_m_s2_per_sqrt_s: 0.5,
            seed: 3,
            ..DeadReckoning::default()
        },
        ..Px4Sim::default()
    };
    let xy_vel_max = f64::from(params.LNDMC_XY_VEL_MAX);
    let mut sim = Sim::new(params.clone());
    sim.px4 = Px4::with_sim(params, sim_opts);
    sim.vision = true;
    sim.run(3.0);
    assert!(sim.px4.local_position_valid());
    // Without GPS there is no Hold (no global position): a companion takes off in Offboard.
    sim.arm_and_take_off();
    assert!(!sim.px4.armed(), "armed in Hold without a global position");
    sim.setpoint = Some(position_setpoint(0.0, 0.0, -3.0));
    sim.run(1.0);
    sim.offboard_and_arm();
    assert!(sim.px4.armed());
    assert!(sim.run_until(15.0, |s| s.veh.position.z > 2.5));
    sim.setpoint = None;
    // WHEN vision stops in the air and the vehicle is told to land
    sim.vision = false;
    let since = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]);
    assert!(sim.run_until(10.0, |s| !s.px4.local_position_valid()));
    // THEN it still lands and disarms, although its estimated horizontal speed on the
    // ground is above LNDMC_XY_VEL_MAX: with that velocity invalid, PX4's land detector
    // counts horizontal movement as not known, not as moving
    let mut ground_speed: f64 = 0.0;
    for _ in 0..10_000 {
        if !sim.px4.armed() {
            break;
        }
        if sim.veh.position.z < 0.05 && !sim.px4.ld.landed {
            ground_speed = ground_speed.max(sim.px4.est.vel.xy().norm());
        }
        sim.step();
    }
    assert!(
        !sim.px4.armed(),
        "still armed 40 s after the landing command"
    );
    assert!(
        ground_speed > xy_vel_max,
        "the test needs a drifting estimate: {ground_speed:.2} m/s"
    );
    assert!(sim.veh.position.z < 0.05, "{}", sim.veh.position.z);
    let texts = sim.texts(since, LinkId::Gcs);
    assert!(texts.iter().any(|t| t == "Landing detected\t"), "{texts:?}");
    assert!(
        texts.iter().any(|t| t == "Disarmed by landing\t"),
        "{texts:?}"
    );
}

#[test]
fn offboard_rules_flight_and_land_failsafe() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        ARM,
    );
    assert!(sim.px4.armed());
    let r = sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_DO_SET_MODE,
        SET_OFFBOARD,
    );
    assert_eq!(
        sim.acks(r, LinkId::Onboard),
        vec![
            (MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED),
            (
                MavCmd::MAV_CMD_DO_SET_MODE,
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED
            )
        ]
    );
    // North 2, east 3, 2 m up, facing north.
    sim.setpoint = Some(position_setpoint(2.0, 3.0, -2.0));
    sim.run(0.5);
    let a = sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_DO_SET_MODE,
        SET_OFFBOARD,
    );
    assert_eq!(
        sim.acks(a, LinkId::Onboard),
        vec![(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED); 2]
    );
    assert_eq!(sim.px4.nav_mode(), NavMode::Offboard);
    sim.run(12.0);
    assert!(
        (sim.veh.position - Vector3::new(3.0, 2.0, 2.0)).norm() < 0.1,
        "{:?}",
        sim.veh.position
    );
    assert!((sim.veh.yaw - std::f64::consts::FRAC_PI_2).abs() < 0.02);
    let lp = sim
        .log
        .iter()
        .rev()
        .find_map(|(_, l, m)| match m {
            MavMessage::LOCAL_POSITION_NED(p) if *l == LinkId::Onboard => Some(p.clone()),
            _ => None,
        })
        .expect("local position");
    assert!((lp.x - 2.0).abs() < 0.1 && (lp.y - 3.0).abs() < 0.1 && (lp.z + 2.0).abs() < 0.1);
    let hb = sim.last_heartbeat(LinkId::Onboard);
    assert_eq!((hb.custom_mode, hb.base_mode.bits()), (OFFBOARD, 145));
    // The stream stops: Land failsafe about COM_OF_LOSS_T later.
    let stop = sim.log.len();
    sim.setpoint = None;
    let stop_at = sim.now;
    assert!(sim.run_until(2.0, |s| s.px4.failsafe()));
    let dt = sim.now.secs_since(stop_at);
    assert!(dt > 0.9 && dt < 1.1, "{dt}");
    assert_eq!(sim.px4.nav_mode(), NavMode::Land);
    sim.run(1.1);
    let hb = sim.last_heartbeat(LinkId::Gcs);
    assert_eq!(hb.custom_mode, LAND);
    assert_eq!(hb.system_status, MavState::MAV_STATE_CRITICAL);
    assert!(sim.run_until(15.0, |s| !s.px4.armed()));
    assert!(sim.veh.position.z < 0.02);
    let texts = sim.texts(stop, LinkId::Gcs);
    assert_eq!(
        texts,
        vec![
            "Failsafe activated\t",
            "Landing detected\t",
            "Disarmed by landing\t"
        ]
    );
    assert!(sim.texts(0, LinkId::Onboard).is_empty());
    sim.run(1.1);
    // Back to the user's intention, Offboard (without a signal now).
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).custom_mode, OFFBOARD);
    // Arming in Offboard needs the signal.
    let r = sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        ARM,
    );
    assert_eq!(
        sim.acks(r, LinkId::Onboard),
        vec![(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        )]
    );
}

#[test]
fn offboard_takeoff_and_velocity_landing() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    // Disarmed: Offboard is accepted even without a signal.
    let r = sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_DO_SET_MODE,
        SET_OFFBOARD,
    );
    assert_eq!(
        sim.acks(r, LinkId::Onboard)[0].1,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert_eq!(sim.last_heartbeat(LinkId::Gcs).base_mode.bits(), 1);
    sim.setpoint = Some(position_setpoint(0.0, 0.0, -1.5));
    sim.run(0.5);
    sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        ARM,
    );
    assert!(sim.px4.armed());
    sim.run(0.9);
    assert!(sim.veh.position.z < 1e-6, "spool-up keeps it on the ground");
    sim.run(8.0);
    assert!((sim.veh.position.z - 1.5).abs() < 0.05);
    // A position setpoint on the ground never lands it; a descent velocity does.
    sim.setpoint = Some(position_setpoint(0.0, 0.0, 0.0));
    sim.run(6.0);
    assert!(sim.px4.armed() && sim.veh.on_ground);
    sim.setpoint = Some(velocity_setpoint(0.0, 0.0, 0.5));
    assert!(sim.run_until(5.0, |s| !s.px4.armed()));
}

#[test]
fn offboard_loss_with_px4_default_returns() {
    let params = Px4Params {
        COM_OBL_RC_ACT: 0,
        ..Px4Params::default()
    };
    let mut sim = Sim::new(params);
    sim.run(3.0);
    sim.setpoint = Some(position_setpoint(1.0, 0.0, -2.0));
    sim.run(0.5);
    sim.offboard_and_arm();
    sim.run(8.0);
    sim.setpoint = None;
    assert!(sim.run_until(2.0, |s| s.px4.failsafe()));
    assert_eq!(sim.px4.nav_mode(), NavMode::Return);
    assert!(sim.run_until(80.0, |s| !s.px4.armed()));
    assert!(sim.veh.position.norm() < 0.2, "{:?}", sim.veh.position);
}

#[test]
fn set_message_interval_rules() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(1.0);
    let set = |hz_interval: f32, id: u32| [id as f32, hz_interval, NAN, NAN, NAN, NAN, 0.0];
    let a = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        set(100_000.0, ATTITUDE_DATA::ID),
    );
    assert_eq!(
        sim.acks(a, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_ACCEPTED
    );
    let s = sim.log.len();
    sim.run(5.0);
    assert!((sim.count(s, LinkId::Gcs, ATTITUDE_DATA::ID) as i64 - 50).abs() <= 1);
    // The other link keeps its own rate.
    assert!((sim.count(s, LinkId::Onboard, ATTITUDE_DATA::ID) as i64 - 500).abs() <= 2);
    let f = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        set(100_000.0, HEARTBEAT_DATA::ID),
    );
    assert_eq!(
        sim.acks(f, LinkId::Gcs),
        vec![(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            MavResult::MAV_RESULT_FAILED
        )]
    );
    let mut bad = set(100_000.0, ATTITUDE_DATA::ID);
    bad[2] = 1.0;
    let f = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, bad);
    assert_eq!(sim.acks(f, LinkId::Gcs)[0].1, MavResult::MAV_RESULT_FAILED);
    let f = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        set(1e5, 105),
    );
    assert_eq!(sim.acks(f, LinkId::Gcs)[0].1, MavResult::MAV_RESULT_FAILED);
    // -1 stops, 0 restores the default.
    sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        set(-1.0, ATTITUDE_DATA::ID),
    );
    let s = sim.log.len();
    sim.run(1.0);
    assert_eq!(sim.count(s, LinkId::Gcs, ATTITUDE_DATA::ID), 0);
    let g = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL,
        [ATTITUDE_DATA::ID as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    assert!(
        sim.log[g..]
            .iter()
            .any(|(_, _, m)| matches!(m, MavMessage::MESSAGE_INTERVAL(i) if i.interval_us == -1))
    );
    sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        set(0.0, ATTITUDE_DATA::ID),
    );
    let s = sim.log.len();
    sim.run(2.0);
    assert!((sim.count(s, LinkId::Gcs, ATTITUDE_DATA::ID) as i64 - 30).abs() <= 1);
}

#[test]
fn request_message_home_and_capabilities() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(0.5);
    let req = [HOME_POSITION_DATA::ID as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let d = sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_REQUEST_MESSAGE,
        req,
    );
    assert_eq!(
        sim.acks(d, LinkId::Onboard)[0].1,
        MavResult::MAV_RESULT_DENIED
    );
    assert_eq!(sim.count(d, LinkId::Onboard, HOME_POSITION_DATA::ID), 0);
    sim.run(2.0);
    let a = sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_REQUEST_MESSAGE,
        req,
    );
    let ids: Vec<u32> = sim.log[a..]
        .iter()
        .filter(|(_, l, _)| *l == LinkId::Onboard)
        .map(|(_, _, m)| m.message_id())
        .filter(|id| [HOME_POSITION_DATA::ID, COMMAND_ACK_DATA::ID].contains(id))
        .collect();
    assert_eq!(ids, vec![HOME_POSITION_DATA::ID, COMMAND_ACK_DATA::ID]);
    assert_eq!(
        sim.acks(a, LinkId::Onboard)[0].1,
        MavResult::MAV_RESULT_ACCEPTED
    );
    let c = sim.command(
        LinkId::Onboard,
        COMPANION,
        MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    match &sim.log[c].2 {
        MavMessage::AUTOPILOT_VERSION(v) => assert_eq!(v.capabilities.bits(), 0xE8FF),
        other => panic!("{other:?}"),
    }
    // Commands for another system are ignored without an ACK.
    let mut m = COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
        param1: HOME_POSITION_DATA::ID as f32,
        target_system: 7,
        ..Default::default()
    };
    let n = sim.send(
        LinkId::Onboard,
        COMPANION,
        MavMessage::COMMAND_LONG(m.clone()),
    );
    assert!(sim.acks(n, LinkId::Onboard).is_empty());
    m.target_system = 1;
    m.target_component = 1;
    let n = sim.send(LinkId::Onboard, COMPANION, MavMessage::COMMAND_LONG(m));
    assert_eq!(sim.acks(n, LinkId::Onboard).len(), 1);
}

#[test]
fn gps_and_the_ekf_origin_are_sent_on_request() {
    let req = |id: u32| [id as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let ask = |sim: &mut Sim, id: u32| {
        let n = sim.command(
            LinkId::Onboard,
            COMPANION,
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            req(id),
        );
        let got = sim.log[n..]
            .iter()
            .find(|(_, l, m)| *l == LinkId::Onboard && m.message_id() == id)
            .map(|(_, _, m)| m.clone());
        (sim.acks(n, LinkId::Onboard)[0].1, got)
    };
    // With GPS: a 3D fix at once, the origin once the EKF has aligned.
    let mut sim = Sim::new(Px4Params::default());
    sim.run(0.5);
    match ask(&mut sim, GPS_RAW_INT_DATA::ID) {
        (MavResult::MAV_RESULT_ACCEPTED, Some(MavMessage::GPS_RAW_INT(g))) => {
            assert_eq!(g.fix_type, GpsFixType::GPS_FIX_TYPE_3D_FIX);
            assert!(g.satellites_visible >= 6);
        }
        other => panic!("{other:?}"),
    }
    let (r, _) = ask(&mut sim, GPS_GLOBAL_ORIGIN_DATA::ID);
    assert_eq!(
        r,
        MavResult::MAV_RESULT_DENIED,
        "no origin before alignment"
    );
    sim.run(2.0);
    assert!(matches!(
        ask(&mut sim, GPS_GLOBAL_ORIGIN_DATA::ID),
        (
            MavResult::MAV_RESULT_ACCEPTED,
            Some(MavMessage::GPS_GLOBAL_ORIGIN(_))
        )
    ));
    // Without GPS: neither.
    let mut sim = Sim::new(Px4Params {
        EKF2_GPS_CTRL: 0,
        EKF2_EV_CTRL: 1,
        ..Px4Params::default()
    });
    sim.run(3.0);
    for id in [GPS_RAW_INT_DATA::ID, GPS_GLOBAL_ORIGIN_DATA::ID] {
        assert_eq!(ask(&mut sim, id), (MavResult::MAV_RESULT_DENIED, None));
    }
    // A companion's origin, without GPS: a global position once vision gives a local one.
    let set = |sim: &mut Sim| {
        sim.send(
            LinkId::Onboard,
            COMPANION,
            MavMessage::SET_GPS_GLOBAL_ORIGIN(SET_GPS_GLOBAL_ORIGIN_DATA {
                latitude: 473_000_000,
                longitude: -85_000_000,
                altitude: 400_000,
                target_system: 1,
                time_usec: 0,
            }),
        )
    };
    set(&mut sim);
    assert!(!sim.px4.global_position_valid(), "no local position yet");
    sim.vision = true;
    sim.run(2.0);
    assert!(sim.px4.global_position_valid());
    match ask(&mut sim, GPS_GLOBAL_ORIGIN_DATA::ID) {
        (MavResult::MAV_RESULT_ACCEPTED, Some(MavMessage::GPS_GLOBAL_ORIGIN(g))) => {
            assert_eq!(
                (g.latitude, g.longitude, g.altitude),
                (473_000_000, -85_000_000, 400_000)
            );
        }
        other => panic!("{other:?}"),
    }
    // With GPS, EKF2 keeps its own.
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    set(&mut sim);
    match ask(&mut sim, GPS_GLOBAL_ORIGIN_DATA::ID) {
        (MavResult::MAV_RESULT_ACCEPTED, Some(MavMessage::GPS_GLOBAL_ORIGIN(g))) => {
            assert_eq!(g.latitude, 473_977_420);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn arm_disarm_param_rules() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    let n = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    assert!(sim.acks(n, LinkId::Gcs).is_empty());
    assert_eq!(
        sim.texts(n, LinkId::Gcs),
        vec!["Unsupported ARM_DISARM param: 2.000\t"]
    );
    assert!(!sim.px4.armed());
    // PX4 rounds param1 (roundf): 0.5 arms, 0.4 disarms.
    let n = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    assert_eq!(sim.acks(n, LinkId::Gcs).len(), 1);
    assert!(sim.px4.armed());
    let n = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [0.4, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    assert_eq!(
        sim.acks(n, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_ACCEPTED
    );
    assert!(!sim.px4.armed());
    // Arming in Land is refused (Land prevents arming).
    sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]);
    let n = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    assert_eq!(
        sim.acks(n, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
    assert_eq!(
        sim.texts(n, LinkId::Gcs),
        vec!["Arming denied: Resolve system health failures first\t"]
    );
}

#[test]
fn preflight_auto_disarm_after_eleven_seconds() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    let s = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    let armed_at = sim.now;
    assert!(sim.run_until(20.0, |s| !s.px4.armed()));
    assert!((sim.now.secs_since(armed_at) - 11.0).abs() < 0.02);
    assert_eq!(
        sim.texts(s, LinkId::Gcs),
        vec![
            "Armed by external command\t",
            "Disarmed by auto preflight disarming\t"
        ]
    );
}

#[test]
fn crash_disarms_and_reports_and_ground_truth_goes_to_gcs() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    sim.arm_and_take_off();
    assert!(sim.run_until(10.0, |s| s.px4.nav_mode() == NavMode::Hold));
    let s = sim.log.len();
    sim.px4.set_ground_truth(
        sim.now,
        GroundTruth {
            distance_to_target_m: 4.0,
            collisions: 0,
            position: sim.veh.position,
        },
    );
    sim.run(0.1);
    sim.px4.crash(sim.now, "wall");
    sim.px4.set_ground_truth(
        sim.now,
        GroundTruth {
            distance_to_target_m: 4.0,
            collisions: 1,
            position: sim.veh.position,
        },
    );
    assert!(!sim.px4.armed() && sim.px4.crashed());
    sim.run(2.0);
    assert!(sim.veh.on_ground);
    let texts = sim.texts(s, LinkId::Gcs);
    assert!(texts.iter().any(|t| t == "SIM: crash: wall"), "{texts:?}");
    assert!(
        texts.iter().any(|t| t.starts_with("SIM: collision 1 at")),
        "{texts:?}"
    );
    assert!(sim.log[s..].iter().any(|(_, l, m)| *l == LinkId::Gcs
        && matches!(m, MavMessage::NAMED_VALUE_FLOAT(v) if v.name.to_str() == Ok("gt_dist") && v.value == 4.0)));
    assert_eq!(sim.count(s, LinkId::Onboard, NAMED_VALUE_FLOAT_DATA::ID), 0);
    let crash_text = sim.log[s..].iter().find_map(|(_, _, m)| match m {
        MavMessage::STATUSTEXT(t) if t.text.to_str() == Ok("SIM: crash: wall") => Some(t.severity),
        _ => None,
    });
    assert_eq!(crash_text, Some(MavSeverity::MAV_SEVERITY_EMERGENCY));
    let n = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    assert_eq!(
        sim.acks(n, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_TEMPORARILY_REJECTED
    );
}

#[test]
fn setpoint_frame_and_mask_checks() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    let mut sp = position_setpoint(1.0, 1.0, -1.0);
    sp.coordinate_frame = MavFrame::MAV_FRAME_LOCAL_ENU;
    let n = sim.send(
        LinkId::Gcs,
        GCS,
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp.clone()),
    );
    assert_eq!(
        sim.texts(n, LinkId::Gcs),
        vec!["SET_POSITION_TARGET_LOCAL_NED coordinate frame 4 unsupported"]
    );
    sp.coordinate_frame = MavFrame::MAV_FRAME_LOCAL_NED;
    sp.type_mask = PositionTargetTypemask::from_bits_truncate(0x0DFF);
    let n = sim.send(
        LinkId::Gcs,
        GCS,
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp),
    );
    assert_eq!(
        sim.texts(n, LinkId::Gcs),
        vec!["SET_POSITION_TARGET_LOCAL_NED invalid"]
    );
    assert!(!sim.px4.offboard_signal(sim.now));
    // BODY_NED velocity is rotated by the heading (facing east: body forward = east).
    let mut v = velocity_setpoint(1.0, 0.0, 0.0);
    v.coordinate_frame = MavFrame::MAV_FRAME_BODY_NED;
    sim.send(
        LinkId::Onboard,
        COMPANION,
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(v),
    );
    let sp = sim.px4.offboard.expect("stored");
    assert!(sp.vel.x.abs() < 1e-9 && (sp.vel.y - 1.0).abs() < 1e-9 && sp.pos.x.is_nan());
    assert!(sim.px4.offboard_signal(sim.now));
}

#[test]
fn telemetry_is_converted_to_ned_frd() {
    let mut px4 = Px4::new(Px4Params::default());
    let mut veh = Vehicle::new(
        VehicleParams::default(),
        Vector3::new(1.0, 2.0, 3.0),
        FRAC_PI_2,
    );
    veh.velocity = Vector3::new(0.0, 1.0, 0.0); // northward, facing north
    veh.pitch = 0.2; // FLU: nose down
    veh.roll = -0.1; // FLU: left wing down
    veh.on_ground = false;
    let now = Timestamp::from_secs_f64(3.0);
    px4.update(now, &veh);
    let mut got = (None, None, None, None);
    while let Some((LinkId::Onboard, m)) | Some((LinkId::Gcs, m)) = px4.poll_transmit(now) {
        match m {
            MavMessage::ATTITUDE(a) => got.0 = Some(a),
            MavMessage::LOCAL_POSITION_NED(p) => got.1 = Some(p),
            MavMessage::ODOMETRY(o) => got.2 = Some(o),
            MavMessage::GLOBAL_POSITION_INT(g) => got.3 = Some(g),
            _ => {}
        }
    }
    let a = got.0.expect("attitude");
    assert!(
        (a.pitch + 0.2).abs() < 1e-6,
        "FRD nose down is negative pitch"
    );
    assert!((a.roll + 0.1).abs() < 1e-6);
    assert!(a.yaw.abs() < 1e-6, "facing north is yaw 0 in NED");
    let p = got.1.expect("local position");
    assert_eq!((p.x, p.y, p.z, p.vx), (2.0, 1.0, -3.0, 1.0));
    let o = got.2.expect("odometry");
    assert!(
        (o.vx - 1.0 * 0.2f32.cos()).abs() < 1e-3 && o.vy.abs() < 0.05,
        "{o:?}"
    );
    let g = got.3.expect("global position");
    // 2 m north, 1 m east of the origin; home was set here (disarmed, landed) so relative_alt 0.
    assert!(g.lat > 473_977_420 && g.lon > 85_455_940, "{g:?}");
    assert_eq!((g.alt, g.relative_alt), (491_000, 0));
    assert_eq!(g.hdg, 0);
}

#[test]
fn offboard_body_velocity_with_yaw_rate_turns() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    sim.setpoint = Some(position_setpoint(0.0, 0.0, -2.0));
    sim.run(0.5);
    sim.offboard_and_arm();
    sim.run(8.0);
    // Facing north (yaw 0 NED); turn clockwise at 0.3 rad/s for 3 s while hovering.
    let mut sp = velocity_setpoint(0.0, 0.0, 0.0);
    sp.coordinate_frame = MavFrame::MAV_FRAME_BODY_NED;
    sp.type_mask = PositionTargetTypemask::from_bits_truncate(0x05C7);
    sp.yaw_rate = 0.3;
    sim.setpoint = Some(sp);
    let y0 = sim.veh.yaw;
    sim.run(3.0);
    let turned = wrap_pi(y0 - sim.veh.yaw);
    assert!((turned - 0.9).abs() < 0.15, "turned {turned}");
    assert!((sim.veh.position.z - 2.0).abs() < 0.1);
}

#[test]
fn mode_texts_for_gcs_senders_and_takeoff_armed_later() {
    let mut sim = Sim::new(Px4Params::default());
    sim.run(3.0);
    sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    let n = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_DO_SET_MODE, SET_OFFBOARD);
    // The MAVLink module's immediate ACCEPTED, then Commander's refusal.
    assert_eq!(
        sim.acks(n, LinkId::Gcs)
            .iter()
            .map(|a| a.1)
            .collect::<Vec<_>>(),
        vec![
            MavResult::MAV_RESULT_ACCEPTED,
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        ]
    );
    assert_eq!(
        sim.texts(n, LinkId::Gcs),
        vec!["Switching to Offboard is currently not available\t"]
    );
    // Rate limited to 1/s.
    let n = sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_DO_SET_MODE, SET_OFFBOARD);
    assert!(sim.texts(n, LinkId::Gcs).is_empty());
    sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        [0.0; 7],
    );
    // Takeoff selected while disarmed, then armed: it climbs after the spool-up.
    let n = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_NAV_TAKEOFF,
        [0.0, 0.0, 0.0, NAN, NAN, NAN, NAN],
    );
    assert_eq!(
        sim.acks(n, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_ACCEPTED
    );
    sim.command(LinkId::Gcs, GCS, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, ARM);
    assert!(sim.run_until(10.0, |s| s.px4.nav_mode() == NavMode::Hold));
    sim.run(5.0);
    assert!((sim.veh.position.z - 2.5).abs() < 0.1);
    let n = sim.command(
        LinkId::Gcs,
        GCS,
        MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH,
        [0.0; 7],
    );
    assert_eq!(
        sim.acks(n, LinkId::Gcs)[0].1,
        MavResult::MAV_RESULT_ACCEPTED
    );
    let texts = sim.texts(n, LinkId::Gcs);
    assert_eq!(texts[0], "Returning to launch\t");
    assert!(texts[1].starts_with("RTL: start return at"), "{texts:?}");
    assert!(sim.run_until(90.0, |s| !s.px4.armed()));
    assert_eq!(sim.px4.nav_mode(), NavMode::Hold);
}

#[test]
fn param_and_mission_protocols() {
    let mut sim = Sim::new(Px4Params::default());
    let n = sim.send(
        LinkId::Gcs,
        GCS,
        MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        }),
    );
    let values: Vec<PARAM_VALUE_DATA> = sim.log[n..]
        .iter()
        .filter_map(|(_, _, m)| match m {
            MavMessage::PARAM_VALUE(v) => Some(v.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(values.len(), Px4Params::NAMES.len() + 1);
    assert_eq!(values[0].param_id.to_str(), Ok("_HASH_CHECK"));
    assert_eq!(values[0].param_type, MavParamType::MAV_PARAM_TYPE_UINT32);
    let obl = values
        .iter()
        .find(|v| v.param_id.to_str() == Ok("COM_OBL_RC_ACT"))
        .expect("listed");
    assert_eq!(obl.param_value.to_bits(), 4);
    // target_system 0 is not ours for PARAM messages.
    let n = sim.send(
        LinkId::Gcs,
        GCS,
        MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 0,
            target_component: 0,
        }),
    );
    assert_eq!(sim.log.len(), n);
    let set = PARAM_SET_DATA {
        param_value: f32::from_bits(3),
        target_system: 1,
        target_component: 1,
        param_id: "COM_OBL_RC_ACT".into(),
        param_type: MavParamType::MAV_PARAM_TYPE_INT32,
    };
    sim.send(LinkId::Gcs, GCS, MavMessage::PARAM_SET(set.clone()));
    assert_eq!(sim.px4.params().COM_OBL_RC_ACT, 3);
    let wrong_type = PARAM_SET_DATA {
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        ..set
    };
    let n = sim.send(LinkId::Gcs, GCS, MavMessage::PARAM_SET(wrong_type));
    assert_eq!(sim.log.len(), n);
    let n = sim.send(
        LinkId::Gcs,
        GCS,
        MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }),
    );
    assert!(
        matches!(&sim.log[n].2, MavMessage::MISSION_COUNT(c) if c.count == 0 && c.target_system == 255)
    );

    let mut p = Px4Params::default();
    let unknown = p
        .apply_param_file(
            "# comment\n1 1 COM_OBL_RC_ACT 0 6\nparam set MIS_TAKEOFF_ALT 1.5\nEKF2_OF_CTRL 1\n",
        )
        .expect("parses");
    assert_eq!((p.COM_OBL_RC_ACT, p.MIS_TAKEOFF_ALT), (0, 1.5));
    assert_eq!(unknown, vec!["EKF2_OF_CTRL".to_string()]);
    assert!(p.apply_param_file("COM_OBL_RC_ACT x\n").is_err());
}

#[test]
fn signs_and_refuses_unsigned_frames_once_setup_signing_arrived() {
    use crate::autopilot::signing::{Signer, SigningEpoch, SigningKey, Verifier};
    use crate::autopilot::wire::{Deframer, encode, encode_signed};
    let key = SigningKey::from_bytes([3; 32]);
    let mut px4 = Px4::new(Px4Params::default());
    let feed = |px4: &mut Px4, now: Timestamp, bytes: &[u8]| {
        let mut d = Deframer::new();
        d.push(bytes);
        while let Some(f) = d.next_frame() {
            px4.handle_frame(now, LinkId::Onboard, &f.unwrap());
        }
    };
    let frames_out = |px4: &mut Px4, now: Timestamp| {
        let mut out = Vec::new();
        while let Some((link, m)) = px4.poll_transmit(now) {
            if link == LinkId::Onboard {
                px4.encode(link, px4.header(), &m, &mut out);
            }
        }
        out
    };
    let capabilities = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        target_system: 1,
        target_component: 1,
        param1: 1.0,
        ..COMMAND_LONG_DATA::default()
    });
    let acks = |bytes: &[u8]| {
        let mut d = Deframer::new();
        d.push(bytes);
        std::iter::from_fn(|| d.next_frame().map(|f| f.map(|f| (f.signed(), f.message))))
            .filter_map(Result::ok)
            .filter(|(_, m)| matches!(m, MavMessage::COMMAND_ACK(_)))
            .map(|(signed, _)| signed)
            .collect::<Vec<bool>>()
    };
    // Before SETUP_SIGNING: unsigned in, unsigned out, as always.
    let t0 = Timestamp::from_secs_f64(1.0);
    let mut b = Vec::new();
    encode(COMPANION, &capabilities, &mut b);
    feed(&mut px4, t0, &b);
    assert_eq!(acks(&frames_out(&mut px4, t0)), vec![false]);
    assert_eq!(px4.signing(LinkId::Onboard), None);

    let t1 = Timestamp::from_secs_f64(2.0);
    let setup = MavMessage::SETUP_SIGNING(SETUP_SIGNING_DATA {
        initial_timestamp: SigningEpoch::LOCKSTEP.ticks(t1),
        target_system: 1,
        target_component: 1,
        secret_key: *key.bytes(),
    });
    b.clear();
    encode(COMPANION, &setup, &mut b);
    feed(&mut px4, t1, &b);
    assert_eq!(px4.signing(LinkId::Onboard), Some(0));
    assert_eq!(px4.signing(LinkId::Gcs), None, "only the link it came on");

    // Unsigned: refused, no answer.
    let t2 = Timestamp::from_secs_f64(3.0);
    b.clear();
    encode(COMPANION, &capabilities, &mut b);
    feed(&mut px4, t2, &b);
    let out = frames_out(&mut px4, t2);
    assert!(acks(&out).is_empty());
    assert_eq!(px4.signing(LinkId::Onboard), Some(1));
    // Everything it sends now is signed, with timestamps from the companion's clock.
    let mut v = Verifier::new(key.clone());
    let mut d = Deframer::new();
    d.push(&out);
    let mut n = 0;
    while let Some(f) = d.next_frame() {
        let f = f.unwrap();
        assert!(v.check(f.raw).valid());
        n += 1;
    }
    assert!(n > 0);
    assert!(v.newest() >= SigningEpoch::LOCKSTEP.ticks(t2));
    // Signed: answered, signed.
    let mut companion = Signer::new(key, 0, SigningEpoch::LOCKSTEP);
    b.clear();
    encode_signed(COMPANION, &capabilities, &mut companion, t2, &mut b);
    feed(&mut px4, t2, &b);
    assert_eq!(acks(&frames_out(&mut px4, t2)), vec![true]);
    assert_eq!(px4.signing(LinkId::Onboard), Some(1));
}
