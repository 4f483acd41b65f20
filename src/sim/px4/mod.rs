//! The PX4 stand-in: commander, navigator, land detector, offboard rules and the MAVLink streams
//! of PX4 SITL, sans-IO.
//!
//! It behaves toward a companion computer (the `Onboard` link, PX4's 14580 -> 14540) and a ground
//! station (the `Gcs` link, 18570 -> 14550) the way `/work/shared/docs/px4-behaviour.md` describes
//! PX4 v1.16-era SITL: the same HEARTBEAT contents, default stream rates, command results,
//! STATUSTEXT texts (with PX4's trailing `'\t'` where PX4's format string has one), mode rules,
//! failsafes and land detector. `sitl/MAVLINK.md` documents what is modelled and what is not.
//!
//! It works at the message level: the caller frames and sends the [`MavMessage`]s that
//! [`Px4::poll_transmit`] yields (with [`Px4::header`], through [`Px4::encode`], which signs on a
//! link that has a key) and hands every received frame to [`Px4::handle_frame`] (or a bare
//! message to [`Px4::handle_message`], which checks no signature). [`Px4::update`] must be called every physics step with the simulated
//! [`Vehicle`]; [`Px4::control_target`] is what the vehicle's position controller flies.
//! Internally everything is ENU/FLU; NED/FRD appears only in the MAVLink messages, converted
//! with [`crate::frames`].
//!
//! The code is split by concern: `params` (the PX4 parameters and the stand-in's own
//! settings), `commander` (modes, arming, commands and their ACKs, the health report), `link`
//! (the two links, their streams, STATUSTEXT, signing and the message dispatch), `telemetry`
//! (the messages PX4 sends), `estimator` (EKF2's stand-in), `offboard` (setpoints), `manual`
//! (MANUAL_CONTROL and the manual modes), `navigator` (the auto modes' targets) and `failsafe`
//! (the loss failsafes, RTL, the land detector and auto-disarm).

// PX4 still serves SET_MODE, PING, BODY_NED and the older request commands, so do we.
#![allow(deprecated)]

mod commander;
mod estimator;
mod failsafe;
mod link;
mod manual;
mod navigator;
mod offboard;
mod params;
mod telemetry;
#[cfg(test)]
mod tests;

pub use crate::autopilot::params::ParamValue;
pub use commander::NavMode;
pub use link::{LinkId, message_id};
pub use manual::stick_expo_deadzone;
pub use params::{Px4Error, Px4Params, Px4Sim};

use crate::frames::{Geodetic, enu_to_ned};
use crate::msg::{FlightMode, LandedState};
use crate::sim::estimator::HorizontalEstimator;
use crate::sim::vehicle::{ControlTarget, Vehicle};
use crate::time::Timestamp;
use estimator::Estimate;
use failsafe::{LandDetector, RtlPhase};
use link::{Link, chunks, statustext_msg};
use manual::{ManualCtl, ManualInput};
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use nalgebra::{Vector2, Vector3};
use offboard::OffboardSetpoint;
use serde::{Deserialize, Serialize};

/// Ground truth from the world, reported to the ground station only (see `sitl/MAVLINK.md`).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// Distance from the vehicle to the mission target, metres.
    pub distance_to_target_m: f64,
    /// Collisions so far.
    pub collisions: u32,
    /// True vehicle position, ENU metres.
    pub position: Vector3<f64>,
}

/// The PX4 stand-in. See the module documentation.
#[derive(Clone, Debug)]
pub struct Px4 {
    p: Px4Params,
    sim: Px4Sim,
    sysid: u8,
    compid: u8,
    now: Timestamp,
    links: [Link; 2],
    est: Estimate,
    prev_att: Option<(Timestamp, f64, f64, f64)>,
    have_vehicle: bool,
    crashed: bool,
    aligned: bool,
    armed: bool,
    armed_at: Timestamp,
    takeoff_since_arming: bool,
    nav: NavMode,
    intent: NavMode,
    failsafe: bool,
    home: Option<(Vector3<f64>, f64)>,
    ld: LandDetector,
    landed_since: Timestamp,
    target: ControlTarget,
    offboard: Option<OffboardSetpoint>,
    tko_ramp_start: Option<Timestamp>,
    /// Integrated heading for yaw-rate setpoints: (NED yaw, time of the last integration).
    yaw_rate_sp: Option<(f64, Timestamp)>,
    hold_target: (Vector3<f64>, f64),
    takeoff_alt: f64,
    pending_takeoff_amsl: f64,
    land_xy: (f64, f64, f64),
    rtl_phase: RtlPhase,
    rtl_alt: f64,
    battery: f64,
    consumed_mah: f64,
    last_update: Option<Timestamp>,
    /// The health and arming-check report, as EVENTs.
    health: super::health::HealthReport,
    /// The companion's clock on ours (TIMESYNC), for ODOMETRY's time.
    timesync: super::timesync::Timesync,
    next_event_sequence_at: Timestamp,
    mode_text_at: Option<Timestamp>,
    ground_truth: Option<GroundTruth>,
    gt_next: Timestamp,
    gt_collisions: u32,
    onboard_hb_at: Option<Timestamp>,
    onboard_lost: bool,
    gcs_hb_at: Option<Timestamp>,
    gcs_lost: bool,
    unix_offset_us: i64,
    /// Heading error state: (wander, time of the last update), and its random numbers.
    yaw_err: Option<(f64, Timestamp)>,
    /// The estimate's heading minus the truth's as of the last update, radians.
    heading_offset: f64,
    /// The low-passed wander ([`Px4Sim::yaw_error_smooth_s`]).
    yaw_err_smooth: f64,
    yaw_rng: rand_chacha::ChaCha8Rng,
    /// GPS position and velocity error (east/north, metres and m/s) and when they were last
    /// advanced (see [`Px4Sim::gps_velocity_error_mps`]), and its random numbers.
    gps_err: Option<(Vector2<f64>, Vector2<f64>, Timestamp)>,
    gps_rng: rand_chacha::ChaCha8Rng,
    /// The last MANUAL_CONTROL, and whether its loss has been reported.
    manual: Option<ManualInput>,
    manual_lost: bool,
    /// Whether a user mode change happened since boot (the first manual control then no longer
    /// switches Hold to Position).
    intent_changed: bool,
    man_ctl: ManualCtl,
    /// GPS off: the horizontal estimator (None with GPS), the true horizontal position and
    /// velocity last observed, and the velocity before it (for the true acceleration).
    hekf: Option<HorizontalEstimator>,
    /// GPS off: the global origin a companion set with SET_GPS_GLOBAL_ORIGIN (EKF2 takes one
    /// while it has no GNSS of its own); with it, a valid local position is a global one.
    external_origin: Option<Geodetic>,
    truth_xy: (Vector2<f64>, Vector2<f64>),
    prev_vel: Option<(Timestamp, Vector2<f64>)>,
    /// What the vehicle's controller flies: the target moved from the estimate to the truth.
    target_truth: ControlTarget,
}

impl Px4 {
    /// A freshly booted PX4 (boot = `Timestamp::ZERO` of the simulation clock) with the default
    /// stand-in settings.
    pub fn new(params: Px4Params) -> Self {
        Self::with_sim(params, Px4Sim::default())
    }

    /// A freshly booted PX4 with explicit stand-in settings.
    pub fn with_sim(params: Px4Params, sim: Px4Sim) -> Self {
        let sysid = params.MAV_SYS_ID.clamp(1, 255) as u8;
        let compid = params.MAV_COMP_ID.clamp(1, 255) as u8;
        let unix_offset_us = sim.boot_unix_us as i64;
        let yaw_seed = sim.yaw_error_seed;
        let gps_seed = sim.gps_error_seed;
        Px4 {
            p: params,
            sim,
            sysid,
            compid,
            now: Timestamp::ZERO,
            links: [Link::new(LinkId::Gcs), Link::new(LinkId::Onboard)],
            est: Estimate {
                on_ground: true,
                ..Estimate::default()
            },
            prev_att: None,
            have_vehicle: false,
            crashed: false,
            aligned: false,
            armed: false,
            armed_at: Timestamp::ZERO,
            takeoff_since_arming: false,
            nav: NavMode::Hold,
            intent: NavMode::Hold,
            failsafe: false,
            home: None,
            ld: LandDetector::landed_now(),
            landed_since: Timestamp::ZERO,
            target: ControlTarget::Idle,
            offboard: None,
            tko_ramp_start: None,
            yaw_rate_sp: None,
            hold_target: (Vector3::zeros(), 0.0),
            takeoff_alt: 0.0,
            pending_takeoff_amsl: f64::NAN,
            land_xy: (0.0, 0.0, 0.0),
            rtl_phase: RtlPhase::Climb,
            rtl_alt: 0.0,
            battery: 1.0,
            consumed_mah: 0.0,
            last_update: None,
            health: super::health::HealthReport::default(),
            timesync: super::timesync::Timesync::default(),
            next_event_sequence_at: Timestamp::ZERO,
            mode_text_at: None,
            ground_truth: None,
            gt_next: Timestamp::ZERO,
            gt_collisions: 0,
            onboard_hb_at: None,
            onboard_lost: false,
            gcs_hb_at: None,
            gcs_lost: false,
            yaw_err: None,
            heading_offset: 0.0,
            yaw_err_smooth: 0.0,
            yaw_rng: rand::SeedableRng::seed_from_u64(yaw_seed),
            gps_err: None,
            gps_rng: rand::SeedableRng::seed_from_u64(gps_seed),
            unix_offset_us,
            manual: None,
            manual_lost: false,
            intent_changed: false,
            man_ctl: ManualCtl::default(),
            hekf: None,
            external_origin: None,
            truth_xy: (Vector2::zeros(), Vector2::zeros()),
            prev_vel: None,
            target_truth: ControlTarget::Idle,
        }
    }

    /// The header to frame outgoing messages with (our sysid/compid; the framing layer owns the
    /// sequence number).
    pub fn header(&self) -> MavHeader {
        MavHeader {
            system_id: self.sysid as u32,
            component_id: self.compid,
            sequence: 0,
        }
    }

    /// Whether the motors are armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The current navigation state (what HEARTBEAT reports).
    pub fn nav_mode(&self) -> NavMode {
        self.nav
    }

    /// The current mode as the shared [`FlightMode`].
    pub fn flight_mode(&self) -> FlightMode {
        self.nav.flight_mode()
    }

    /// Whether a failsafe action is active.
    pub fn failsafe(&self) -> bool {
        self.failsafe
    }

    /// Whether the crash flag was set by [`Px4::crash`].
    pub fn crashed(&self) -> bool {
        self.crashed
    }

    /// Home position (ENU metres, yaw) once valid.
    pub fn home(&self) -> Option<(Vector3<f64>, f64)> {
        self.home
    }

    /// The parameters in effect.
    pub fn params(&self) -> &Px4Params {
        &self.p
    }

    /// What the vehicle's position controller should fly, as of the last [`Px4::update`], in
    /// the true frame: PX4's controller flies on its estimate, so with GPS off a target is
    /// moved by the estimate's error (the vehicle goes where PX4 believes the target is).
    pub fn control_target(&self) -> ControlTarget {
        self.target_truth
    }

    /// PX4's position estimate (ENU metres), what LOCAL_POSITION_NED reports.
    pub fn estimated_position(&self) -> Vector3<f64> {
        self.est.pos
    }

    /// The landed state as EXTENDED_SYS_STATE reports it.
    pub fn landed_state(&self) -> LandedState {
        match self.mav_landed_state() {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND => LandedState::OnGround,
            MavLandedState::MAV_LANDED_STATE_IN_AIR => LandedState::InAir,
            MavLandedState::MAV_LANDED_STATE_TAKEOFF => LandedState::Takeoff,
            MavLandedState::MAV_LANDED_STATE_LANDING => LandedState::Landing,
            _ => LandedState::Undefined,
        }
    }

    /// Marks a collision: motors off at once, EMERGENCY STATUSTEXT (to GCS-connected links, as
    /// every STATUSTEXT), crash flag set (arming refused afterwards).
    pub fn crash(&mut self, now: Timestamp, what: &str) {
        self.now = self.now.max(now);
        self.crashed = true;
        let text = format!("SIM: crash: {what}");
        self.statustext(now, MavSeverity::MAV_SEVERITY_EMERGENCY, &text);
        if self.armed {
            self.armed = false;
            self.failsafe = false;
            self.set_nav(now, self.intent);
        }
    }

    /// Ground truth from the world for the Gcs link: NAMED_VALUE_FLOAT `gt_dist`, `gt_coll`,
    /// `gt_x`/`gt_y`/`gt_z` (true position, NED) at `ground_truth_hz`, and a STATUSTEXT
    /// "SIM: collision N at ..." when the collision count grows. Not subject to the
    /// GCS-heartbeat rule (these are not PX4 messages).
    pub fn set_ground_truth(&mut self, now: Timestamp, gt: GroundTruth) {
        self.now = self.now.max(now);
        if gt.collisions > self.gt_collisions {
            let ned = enu_to_ned(gt.position);
            let text = format!(
                "SIM: collision {} at N {:.2} E {:.2} D {:.2}",
                gt.collisions, ned.x, ned.y, ned.z
            );
            for chunk in chunks(&text) {
                self.links[LinkId::Gcs.index()]
                    .out
                    .push_back(statustext_msg(MavSeverity::MAV_SEVERITY_WARNING, &chunk));
            }
        }
        self.gt_collisions = gt.collisions;
        self.ground_truth = Some(gt);
    }

    /// Runs commander, navigator, land detector and failsafes for the vehicle as it is at `now`.
    /// Call it every physics step, then fly [`Px4::control_target`].
    pub fn update(&mut self, now: Timestamp, vehicle: &Vehicle) {
        let dt = self.last_update.map_or(0.0, |t| now.secs_since(t).max(0.0));
        self.last_update = Some(now);
        self.now = self.now.max(now);
        self.observe(now, vehicle);

        if !self.aligned && now.as_secs_f64() >= self.sim.ekf_align_time_s {
            self.aligned = true;
            if !self.armed && self.ld.landed && self.home.is_none() {
                self.home = Some((self.est.pos, self.est.yaw));
            }
        }

        // Battery: drains while armed down to the floor.
        if self.armed && dt > 0.0 {
            let floor = (self.p.SIM_BAT_MIN_PCT as f64 / 100.0).clamp(0.0, 1.0);
            let drain = self.p.SIM_BAT_DRAIN.max(1.0) as f64;
            self.battery = (self.battery - dt / drain).max(floor);
            self.consumed_mah += BATTERY_CURRENT_A * dt / 3.6;
        }

        self.links_health(now);
        self.report_health(now);
        self.land_detector(now);

        // Manual control: loss and regain reports, and the loss failsafe.
        let manual = self.manual_control_present(now);
        if self.manual.is_some() && manual == self.manual_lost {
            self.manual_lost = !manual;
            if manual {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Manual control regained\t",
                );
            } else {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "Manual control lost\t",
                );
            }
        }
        if self.armed && self.nav.needs_manual_control() && !self.failsafe && !manual {
            self.manual_loss_failsafe(now);
        }

        // Position loss (GPS off, vision gone for EKF2_NOAID_TOUT) in a mode that needs it:
        // Position falls back to Altitude with manual control, the auto modes to Land (which
        // then descends without horizontal position control). Offboard goes through its own
        // signal loss: position and velocity setpoints need a valid local position.
        if self.armed
            && !self.failsafe
            && !self.local_position_valid()
            && matches!(
                self.nav,
                NavMode::Hold | NavMode::Takeoff | NavMode::Return | NavMode::Position
            )
        {
            let action = if self.nav == NavMode::Position && manual {
                NavMode::Altitude
            } else {
                NavMode::Land
            };
            self.apply_failsafe(now, Some(action));
        }

        // Offboard loss failsafe.
        if self.armed
            && self.nav == NavMode::Offboard
            && !self.failsafe
            && !self.offboard_signal(now)
        {
            self.offboard_failsafe(now);
        }

        self.target = self.navigate(now);
        self.auto_disarm(now);
        if !self.armed {
            self.target = ControlTarget::Idle;
        }
        self.target_truth = self.to_truth(self.target);
    }
}

/// Firmware version reported in AUTOPILOT_VERSION: v1.16.0 release (major<<24|minor<<16|
/// patch<<8|255), the era whose behaviour the stand-in follows.
pub const PX4_VERSION: u32 = 0x0110_00FF;
const BATTERY_CURRENT_A: f64 = 10.0;
const BATTERY_IDLE_CURRENT_A: f64 = 0.5;
