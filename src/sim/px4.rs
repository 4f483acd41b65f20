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

// PX4 still serves SET_MODE, PING, BODY_NED and the older request commands, so do we.
#![allow(deprecated)]

use crate::frames::{
    Geodetic, attitude_flu_to_frd, body_to_map_2d, enu_to_geodetic, enu_to_ned, ned_to_enu,
    wrap_pi, yaw_enu_to_ned, yaw_ned_to_enu,
};
use crate::msg::{FlightMode, LandedState};
use crate::sim::estimator::{DeadReckoning, EvFusion, EvStats, HorizontalEstimator};
use crate::sim::vehicle::{ControlTarget, Vehicle};
use crate::time::Timestamp;
use mavlink::dialects::common::*;
use mavlink::{MavHeader, Message, MessageData};
use nalgebra::{Rotation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Errors of the PX4 stand-in's configuration input.
#[derive(Debug, thiserror::Error)]
pub enum Px4Error {
    /// A parameter file line could not be parsed.
    #[error("parameter file line {line}: {msg}")]
    ParamLine {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        msg: String,
    },
}

pub use crate::autopilot::params::ParamValue;

trait ParamField: Sized {
    fn to_value(&self) -> ParamValue;
    fn from_value(v: ParamValue) -> Option<Self>;
}
impl ParamField for i32 {
    fn to_value(&self) -> ParamValue {
        ParamValue::Int(*self)
    }
    fn from_value(v: ParamValue) -> Option<Self> {
        match v {
            ParamValue::Int(i) => Some(i),
            ParamValue::Float(_) => None,
        }
    }
}
impl ParamField for f32 {
    fn to_value(&self) -> ParamValue {
        ParamValue::Float(*self)
    }
    fn from_value(v: ParamValue) -> Option<Self> {
        match v {
            ParamValue::Float(f) => Some(f),
            ParamValue::Int(_) => None,
        }
    }
}

macro_rules! px4_params {
    ($( $(#[doc = $doc:literal])* $name:ident : $ty:ident = $default:expr; )*) => {
        /// The PX4 parameters the stand-in models, under their PX4 names (so a PX4 parameter file
        /// fills them). Defaults are PX4's, except where the doc says otherwise. They are also
        /// served through the MAVLink PARAM protocol.
        #[allow(non_snake_case)]
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        #[serde(default, deny_unknown_fields)]
        pub struct Px4Params {
            $( $(#[doc = $doc])* pub $name: $ty, )*
        }

        impl Default for Px4Params {
            fn default() -> Self {
                Px4Params { $( $name: $default, )* }
            }
        }

        impl Px4Params {
            /// Parameter names in the order of the PARAM protocol's indices.
            pub const NAMES: &'static [&'static str] = &[$( stringify!($name) ),*];

            /// The value of a parameter by name.
            pub fn get(&self, name: &str) -> Option<ParamValue> {
                match name {
                    $( stringify!($name) => Some(self.$name.to_value()), )*
                    _ => None,
                }
            }

            /// Sets a parameter; false if the name is unknown or the type does not match.
            pub fn set(&mut self, name: &str, value: ParamValue) -> bool {
                match name {
                    $( stringify!($name) => match <$ty as ParamField>::from_value(value) {
                        Some(v) => { self.$name = v; true }
                        None => false,
                    }, )*
                    _ => false,
                }
            }
        }
    };
}

px4_params! {
    /// System id (1-255). Read once at construction, as PX4 needs a reboot for it.
    MAV_SYS_ID: i32 = 1;
    /// Component id (1-255). Read once at construction.
    MAV_COMP_ID: i32 = 1;
    /// HEARTBEAT.type (2 = quadrotor, as `rc.mc_defaults` sets).
    MAV_TYPE: i32 = 2;
    /// The companion link's MAVLink mode (2 = Onboard). Served only: the stand-in's links are
    /// fixed, as SITL's are started by script (PX4's SITL has no MAV_1_CONFIG either).
    MAV_1_MODE: i32 = 2;
    /// The companion link's forwarding (served only; the stand-in's server forwards).
    MAV_1_FORWARD: i32 = 0;
    /// Offboard signal timeout, seconds (0-60).
    COM_OF_LOSS_T: f32 = 1.0;
    /// Offboard loss action: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold,
    /// 6 Terminate, 7 Disarm. 0-2 need manual control; without it (SITL with no joystick)
    /// NAV_RCL_ACT applies.
    /// Default 4 (Land) as relax's firmware-config sets; PX4's own default is 0.
    COM_OBL_RC_ACT: i32 = 4;
    /// Manual-control loss action: 0 disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm.
    NAV_RCL_ACT: i32 = 2;
    /// Default takeoff altitude above home, metres (0-80).
    MIS_TAKEOFF_ALT: f32 = 2.5;
    /// Auto-disarm after landing, seconds (<= 0 disables).
    COM_DISARM_LAND: f32 = 2.0;
    /// Auto-disarm when no takeoff follows arming, seconds after spool-up (< 0 disables).
    COM_DISARM_PRFLT: f32 = 10.0;
    /// Motor spool-up time after arming, seconds (0-30).
    COM_SPOOLUP_TIME: f32 = 1.0;
    /// Takeoff climb-rate ramp time, seconds (0-5).
    MPC_TKO_RAMP_T: f32 = 3.0;
    /// Auto takeoff climb speed, m/s (1-5).
    MPC_TKO_SPEED: f32 = 1.5;
    /// Horizontal speed limit, m/s. Informational here (the vehicle's `max_speed_xy` flies);
    /// PX4's default is 12, relax's small quad uses 5.
    MPC_XY_VEL_MAX: f32 = 5.0;
    /// Climb speed limit, m/s (informational; the vehicle's `max_speed_up` flies).
    MPC_Z_VEL_MAX_UP: f32 = 3.0;
    /// Descent speed limit, m/s (informational; the vehicle's `max_speed_down` flies).
    MPC_Z_VEL_MAX_DN: f32 = 1.5;
    /// Auto descent speed above MPC_LAND_ALT1, m/s.
    MPC_Z_V_AUTO_DN: f32 = 1.5;
    /// Final landing speed below MPC_LAND_ALT2, m/s (0.3-1.5).
    MPC_LAND_SPEED: f32 = 0.7;
    /// Height where the landing slow-down starts, metres.
    MPC_LAND_ALT1: f32 = 10.0;
    /// Height below which MPC_LAND_SPEED applies, metres.
    MPC_LAND_ALT2: f32 = 5.0;
    /// Altitude acceptance radius of auto takeoff, metres.
    NAV_MC_ALT_RAD: f32 = 0.8;
    /// RTL return altitude above home, metres.
    RTL_RETURN_ALT: f32 = 60.0;
    /// RTL descend altitude above home before landing, metres.
    RTL_DESCEND_ALT: f32 = 30.0;
    /// RTL cone half angle, degrees (0 = off): close to home the return altitude is lower.
    RTL_CONE_ANG: i32 = 45;
    /// Land detector vertical speed limit, m/s; a commanded descent of 1.1× this is needed.
    LNDMC_Z_VEL_MAX: f32 = 0.25;
    /// Land detector horizontal speed limit, m/s.
    LNDMC_XY_VEL_MAX: f32 = 1.5;
    /// Land detector trigger time for the three stages together, seconds.
    LNDMC_TRIG_TIME: f32 = 1.0;
    /// Ground-station heartbeat loss time, seconds.
    COM_DL_LOSS_T: i32 = 10;
    /// Onboard-computer heartbeat loss time, seconds.
    COM_OBC_LOSS_T: f32 = 5.0;
    /// Set home on arming (1) or not (0).
    COM_HOME_EN: i32 = 1;
    /// Simulated battery: seconds to drain from full to SIM_BAT_MIN_PCT while armed.
    SIM_BAT_DRAIN: f32 = 60.0;
    /// Simulated battery floor, percent (0-100).
    SIM_BAT_MIN_PCT: f32 = 50.0;
    /// Battery cells in series (SITL rcS sets 4).
    BAT1_N_CELLS: i32 = 4;
    /// Cell voltage when full, volts.
    BAT1_V_CHARGED: f32 = 4.05;
    /// Cell voltage when empty, volts.
    BAT1_V_EMPTY: f32 = 3.6;
    /// Battery capacity, mAh (-1 unknown: no consumed-charge estimate).
    BAT1_CAPACITY: f32 = -1.0;
    /// Low battery threshold, fraction (QGC requires it).
    BAT_LOW_THR: f32 = 0.15;
    /// Critical battery threshold, fraction (QGC requires it).
    BAT_CRIT_THR: f32 = 0.07;
    /// Emergency battery threshold, fraction (QGC requires it).
    BAT_EMERGEN_THR: f32 = 0.05;
    /// Airframe id (4001 = generic quad).
    SYS_AUTOSTART: i32 = 4001;
    /// Accelerometer 0 device id (QGC requires it).
    CAL_ACC0_ID: i32 = 1_310_988;
    /// Gyro 0 device id (QGC requires it).
    CAL_GYRO0_ID: i32 = 1_310_988;
    /// Magnetometer 0 device id (QGC requires it).
    CAL_MAG0_ID: i32 = 197_388;
    /// Board rotation (QGC requires it).
    SENS_BOARD_ROT: i32 = 0;
    /// Collision prevention distance, metres (-1 off). Not enforced by the stand-in.
    CP_DIST: f32 = -1.0;
    /// GPS fusion control bits (bit 0 horizontal position, 1 altitude, 2 velocity, 3 heading).
    /// Without bit 0 the horizontal position is dead reckoning corrected by external vision
    /// (see [`crate::sim::estimator`]); with it the estimate is the truth (GPS is not modelled
    /// further). PX4's default 7.
    EKF2_GPS_CTRL: i32 = 7;
    /// External vision fusion control bits (bit 0 horizontal position, 1 vertical position,
    /// 2 velocity, 3 yaw). The stand-in fuses ODOMETRY's horizontal position with bit 0 when GPS
    /// is off (EKF2_GPS_CTRL bit 0 clear); the other bits are not modelled. Default 0, as
    /// relax's firmware-config sets.
    EKF2_EV_CTRL: i32 = 0;
    /// Vision position innovation gate, standard deviations (PX4 1.14 on; EKF2_EV_GATE
    /// before). Name, default 5 and the EVP_NOISE/EV_NOISE_MD/EV_QMIN defaults below are as in
    /// PX4's `src/modules/ekf2/params_external_vision.yaml`.
    EKF2_EVP_GATE: f32 = 5.0;
    /// Vision position noise floor, metres (the variance used is at least its square).
    EKF2_EVP_NOISE: f32 = 0.1;
    /// Vision noise source: 0 the message's covariance (floored by EKF2_EVP_NOISE), 1 the
    /// parameters only.
    EKF2_EV_NOISE_MD: i32 = 0;
    /// Vision messages with a lower quality are dropped (-1 = failed, 0 = unknown).
    EKF2_EV_QMIN: i32 = 0;
    /// Vision delay relative to IMU measurements, milliseconds (0-300): subtracted from the
    /// ODOMETRY's time on PX4's clock ([`super::timesync`]) to get the time of the pose.
    EKF2_EV_DELAY: f32 = 0.0;
    /// Dead-reckoning time limit, microseconds: with no aiding fused for this long the local
    /// position is invalid.
    EKF2_NOAID_TOUT: i32 = 5_000_000;
    /// Manual control source: 0 RC only, 1 MAVLink joystick only (SITL's setting), 2 RC and
    /// MAVLink with fallback, 3 RC or MAVLink (the first kept), 4 none. The stand-in has no RC
    /// receiver: MANUAL_CONTROL is taken for 1-3 and ignored for 0 and 4.
    COM_RC_IN_MODE: i32 = 1;
    /// Manual control loss time, seconds: no MANUAL_CONTROL for this long is a loss.
    COM_RC_LOSS_T: f32 = 0.5;
    /// Stick deadzone of the manual position and altitude modes (fraction of full deflection).
    MAN_DEADZONE: f32 = 0.1;
    /// Horizontal speed at full stick in Position mode, m/s (capped by MPC_XY_VEL_MAX).
    MPC_VEL_MANUAL: f32 = 10.0;
    /// Yaw rate at full yaw stick in the manual modes, degrees/s.
    MPC_MAN_Y_MAX: f32 = 150.0;
    /// Horizontal stick expo (0 linear, 1 cubic).
    MPC_XY_MAN_EXPO: f32 = 0.6;
    /// Throttle stick expo in the climb-rate modes.
    MPC_Z_MAN_EXPO: f32 = 0.6;
    /// Yaw stick expo.
    MPC_YAW_EXPO: f32 = 0.6;
    /// Horizontal speed below which centred sticks lock the position, m/s.
    MPC_HOLD_MAX_XY: f32 = 0.8;
    /// Vertical speed below which a centred throttle locks the altitude, m/s.
    MPC_HOLD_MAX_Z: f32 = 0.6;
}

impl Px4Params {
    /// Applies a PX4 parameter file: QGC's `.params` format (`sys comp NAME VALUE TYPE`, `#`
    /// comments), `param set NAME VALUE` lines of an rc script, or plain `NAME VALUE` lines.
    /// Returns the names the stand-in does not model (ignored, as PX4 ignores unknown names).
    pub fn apply_param_file(&mut self, text: &str) -> Result<Vec<String>, Px4Error> {
        let mut unknown = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let tok: Vec<&str> = line.split_whitespace().collect();
            let (name, value) = match tok.as_slice() {
                ["param", "set", n, v, ..] | ["param", "set-default", n, v, ..] => (*n, *v),
                [_, _, n, v, _] => (*n, *v),
                [n, v] => (*n, *v),
                _ => {
                    return Err(Px4Error::ParamLine {
                        line: i + 1,
                        msg: format!("cannot read `{line}`"),
                    });
                }
            };
            let Some(current) = self.get(name) else {
                unknown.push(name.to_string());
                continue;
            };
            let parsed = match current {
                ParamValue::Int(_) => value.parse::<i32>().ok().map(ParamValue::Int),
                ParamValue::Float(_) => value.parse::<f32>().ok().map(ParamValue::Float),
            };
            match parsed {
                Some(v) => {
                    self.set(name, v);
                }
                None => {
                    return Err(Px4Error::ParamLine {
                        line: i + 1,
                        msg: format!("{name}: `{value}` is not a valid {current:?}-typed value"),
                    });
                }
            }
        }
        Ok(unknown)
    }
}

/// Stand-in settings that are not PX4 parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Px4Sim {
    /// Latitude of the local origin, degrees (PX4 SITL's default home: 47.397742).
    pub origin_lat_deg: f64,
    /// Longitude of the local origin, degrees (8.545594).
    pub origin_lon_deg: f64,
    /// Altitude of the local origin, metres AMSL (488).
    pub origin_alt_m: f64,
    /// Time after boot until the estimator has a valid position, seconds (0-60). Before that
    /// arming is denied, system_status is UNINIT and home is not valid.
    pub ekf_align_time_s: f64,
    /// Unix time at boot, microseconds (SYSTEM_TIME; deterministic, not the wall clock).
    pub boot_unix_us: u64,
    /// Rate of the ground-truth NAMED_VALUE_FLOATs on the Gcs link, Hz (0 = off).
    pub ground_truth_hz: f64,
    /// Heading error of the estimator (EKF2's yaw from gyro and magnetometer): the stationary
    /// standard deviation of a first-order Gauss-Markov wander, radians, >= 0. 0 (the default)
    /// reports the true yaw; a real PX4 outdoors is within about 0.01-0.03 rad of the truth
    /// after a good magnetometer calibration.
    pub yaw_error_sigma_rad: f64,
    /// Correlation time of that wander, seconds (> 0; 60: magnetic disturbances and gyro bias
    /// change over tens of seconds).
    pub yaw_error_tau_s: f64,
    /// Constant heading bias on top, radians (a residual magnetometer calibration error).
    pub yaw_error_bias_rad: f64,
    /// Seed of the heading error's random numbers (deterministic runs).
    pub yaw_error_seed: u64,
    /// The accelerometer error behind the dead reckoning when GPS is off (EKF2_GPS_CTRL).
    pub dead_reckoning: DeadReckoning,
    /// With GPS: the estimator's horizontal velocity error, the stationary standard deviation
    /// per axis of a first-order Gauss-Markov process, m/s, >= 0. 0 (the default) reports the
    /// true position and velocity. A u-blox M8N's velocity accuracy is 0.05 m/s.
    /// *(ours)* The position error is that velocity error integrated and pulled back towards
    /// zero with [`Px4Sim::gps_position_error_tau_s`] (GPS position does not drift without
    /// bound), so it wanders smoothly, as EKF2's GPS-fused position does: with 0.05 m/s,
    /// 2 s and 60 s its standard deviation is about 0.5 m per axis, and a 0.18 s step is off by
    /// about 1 cm.
    pub gps_velocity_error_mps: f64,
    /// Correlation time of the velocity error, seconds, > 0 (default 2).
    pub gps_velocity_error_tau_s: f64,
    /// Time constant pulling the position error back, seconds, > 0 (default 60).
    pub gps_position_error_tau_s: f64,
    /// Seed of the GPS error's random numbers (deterministic runs).
    pub gps_error_seed: u64,
    /// Answer DO_SET_MODE twice, ACCEPTED at once and Commander's result after it, as the
    /// PX4 v1.16.0 build in `sitl/px4/` does (PX4 pull requests 24704 and 27343; the default).
    pub double_ack_set_mode: bool,
    /// Where AUTO.LAND touches down when entered at speed: `lag * v + v^2 / (2 * decel)`
    /// ahead of the vehicle. Fitted to the v1.16 SITL (SIH) entering Land at 0.5-3.5 m/s:
    /// 0.51 m past at 0.46 m/s, 1.96 m at 1.78 m/s, 4.79 m at 3.52 m/s (residuals under
    /// 0.14 m). Lag, seconds.
    pub land_brake_lag_s: f64,
    /// ... and deceleration, m/s² (> 0).
    pub land_brake_decel_m_s2: f64,
}

impl Default for Px4Sim {
    fn default() -> Self {
        Px4Sim {
            origin_lat_deg: 47.397742,
            origin_lon_deg: 8.545594,
            origin_alt_m: 488.0,
            ekf_align_time_s: 2.0,
            boot_unix_us: 1_767_225_600_000_000, // 2026-01-01T00:00:00Z
            ground_truth_hz: 2.0,
            yaw_error_sigma_rad: 0.0,
            yaw_error_tau_s: 60.0,
            yaw_error_bias_rad: 0.0,
            yaw_error_seed: 1,
            dead_reckoning: DeadReckoning::default(),
            gps_velocity_error_mps: 0.0,
            gps_velocity_error_tau_s: 2.0,
            gps_position_error_tau_s: 60.0,
            gps_error_seed: 2,
            double_ack_set_mode: true,
            land_brake_lag_s: 0.89,
            land_brake_decel_m_s2: 3.9,
        }
    }
}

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
    fn index(self) -> usize {
        match self {
            LinkId::Gcs => 0,
            LinkId::Onboard => 1,
        }
    }
}

/// PX4 navigation states the stand-in models (`vehicle_status.nav_state`).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum NavMode {
    /// MANUAL (needs manual control; flown as Altitude, see [`Px4`]).
    Manual,
    /// ALTCTL (needs manual control): throttle is a climb rate, sticks a horizontal velocity
    /// without position lock.
    Altitude,
    /// POSCTL (needs manual control and a local position): sticks are horizontal velocity,
    /// throttle a climb rate, centred sticks hold the position.
    Position,
    /// STABILIZED (needs manual control; flown as Altitude).
    Stabilized,
    /// ACRO (needs manual control; flown as Altitude).
    Acro,
    /// AUTO.LOITER, the boot mode.
    Hold,
    /// AUTO.TAKEOFF.
    Takeoff,
    /// AUTO.MISSION (never armable: the stand-in holds no mission).
    Mission,
    /// AUTO.RTL.
    Return,
    /// AUTO.LAND.
    Land,
    /// OFFBOARD.
    Offboard,
    /// TERMINATION (motors off).
    Termination,
}

impl NavMode {
    /// HEARTBEAT.custom_mode: main_mode << 16 | sub_mode << 24.
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = match self {
            NavMode::Manual => (1, 0),
            NavMode::Altitude => (2, 0),
            NavMode::Position => (3, 0),
            NavMode::Stabilized => (7, 0),
            NavMode::Acro => (5, 0),
            NavMode::Hold => (4, 3),
            NavMode::Takeoff => (4, 2),
            NavMode::Mission => (4, 4),
            NavMode::Return => (4, 5),
            NavMode::Land => (4, 6),
            NavMode::Offboard => (6, 0),
            NavMode::Termination => (10, 0),
        };
        (main << 16) | (sub << 24)
    }

    /// The mode for DO_SET_MODE's custom main/sub mode, or PX4's complaint.
    fn from_custom(main: u32, sub: u32) -> Result<NavMode, &'static str> {
        Ok(match main {
            1 => NavMode::Manual,
            2 => NavMode::Altitude,
            3 => NavMode::Position,
            5 => NavMode::Acro,
            6 => NavMode::Offboard,
            7 => NavMode::Stabilized,
            4 => match sub {
                0 | 4 => NavMode::Mission,
                2 => NavMode::Takeoff,
                3 => NavMode::Hold,
                5 => NavMode::Return,
                6 => NavMode::Land,
                _ => return Err("Unsupported auto mode"),
            },
            _ => return Err("Unsupported main mode"),
        })
    }

    /// The name PX4 uses in "Switching to %s is currently not available".
    pub fn name(self) -> &'static str {
        match self {
            NavMode::Manual => "Manual",
            NavMode::Altitude => "Altitude",
            NavMode::Position => "Position",
            NavMode::Stabilized => "Stabilized",
            NavMode::Acro => "Acro",
            NavMode::Hold => "Hold",
            NavMode::Takeoff => "Takeoff",
            NavMode::Mission => "Mission",
            NavMode::Return => "Return",
            NavMode::Land => "Land",
            NavMode::Offboard => "Offboard",
            NavMode::Termination => "Termination",
        }
    }

    /// The shared [`FlightMode`] for this state.
    pub fn flight_mode(self) -> FlightMode {
        match self {
            NavMode::Manual => FlightMode::Manual,
            NavMode::Altitude => FlightMode::Altitude,
            NavMode::Position => FlightMode::Position,
            NavMode::Stabilized => FlightMode::Stabilized,
            NavMode::Acro => FlightMode::Acro,
            NavMode::Hold => FlightMode::Hold,
            NavMode::Takeoff => FlightMode::Takeoff,
            NavMode::Mission => FlightMode::Mission,
            NavMode::Return => FlightMode::Return,
            NavMode::Land => FlightMode::Land,
            NavMode::Offboard => FlightMode::Offboard,
            NavMode::Termination => FlightMode::Other(self.custom_mode()),
        }
    }

    fn needs_manual_control(self) -> bool {
        matches!(
            self,
            NavMode::Manual
                | NavMode::Altitude
                | NavMode::Position
                | NavMode::Stabilized
                | NavMode::Acro
        )
    }

    fn prevents_arming(self) -> bool {
        matches!(self, NavMode::Return | NavMode::Land | NavMode::Termination)
    }

    fn is_auto(self) -> bool {
        matches!(
            self,
            NavMode::Hold | NavMode::Takeoff | NavMode::Mission | NavMode::Return | NavMode::Land
        )
    }
}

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
struct Link {
    id: LinkId,
    streams: Vec<Stream>,
    out: VecDeque<MavMessage>,
    status: VecDeque<(Timestamp, MavSeverity, String)>,
    gcs_heartbeat_at: Option<Timestamp>,
    seen: Vec<(u32, u8)>,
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
    fn new(id: LinkId) -> Self {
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

/// The last offboard setpoint, in PX4's NED with NaN for ignored fields.
#[derive(Copy, Clone, Debug)]
struct OffboardSetpoint {
    at: Timestamp,
    pos: Vector3<f64>,
    vel: Vector3<f64>,
    acc: Vector3<f64>,
    yaw: f64,
    /// NED yaw rate (clockwise), rad/s; used when yaw is ignored.
    yaw_rate: f64,
}

impl OffboardSetpoint {
    fn any_pos(&self) -> bool {
        self.pos.iter().any(|v| v.is_finite())
    }
    fn any_vel(&self) -> bool {
        self.vel.iter().any(|v| v.is_finite())
    }
    fn any_acc(&self) -> bool {
        self.acc.iter().any(|v| v.is_finite())
    }
}

/// The last MANUAL_CONTROL, as PX4's `manual_control_setpoint` (each axis in -1..1).
#[derive(Copy, Clone, Debug, Default)]
struct ManualInput {
    at: Timestamp,
    /// x / 1000: forward (positive) and back.
    pitch: f64,
    /// y / 1000: right (positive) and left.
    roll: f64,
    /// z / 1000 * 2 - 1: PX4 reads MANUAL_CONTROL.z as 0..1000 with 500 at the centre.
    throttle: f64,
    /// r / 1000: yaw right (clockwise, positive) and left.
    yaw: f64,
}

impl ManualInput {
    fn from_message(now: Timestamp, m: &MANUAL_CONTROL_DATA) -> Self {
        // INT16_MAX marks an axis invalid: it reads as centred.
        let axis = |v: i16, centre: f64| {
            if v == i16::MAX {
                centre
            } else {
                (v as f64 / 1000.0).clamp(-1.0, 1.0)
            }
        };
        ManualInput {
            at: now,
            pitch: axis(m.x, 0.0),
            roll: axis(m.y, 0.0),
            throttle: (axis(m.z, 0.5).clamp(0.0, 1.0)) * 2.0 - 1.0,
            yaw: axis(m.r, 0.0),
        }
    }
}

/// PX4's stick shaping (`math::expo_deadzone`): a deadzone, rescaled to full range, then expo
/// (`(1 - e)·v + e·v³`). `v` in -1..1, `expo` in 0..1, `deadzone` in 0..1.
pub fn stick_expo_deadzone(v: f64, expo: f64, deadzone: f64) -> f64 {
    let v = v.clamp(-1.0, 1.0);
    let dz = deadzone.clamp(0.0, 0.99);
    let d = if v.abs() <= dz {
        0.0
    } else {
        (v - dz * v.signum()) / (1.0 - dz)
    };
    let e = expo.clamp(0.0, 1.0);
    (1.0 - e) * d + e * d * d * d
}

/// State of the manual position/altitude controller (FlightTaskManualPosition, simplified).
#[derive(Copy, Clone, Debug, Default)]
struct ManualCtl {
    /// Locked horizontal position (estimate frame), once sticks are centred and slow.
    hold_xy: Option<(f64, f64)>,
    /// Locked altitude, once the throttle is centred and the climb rate small.
    hold_z: Option<f64>,
    /// Heading setpoint (ENU), moved by the yaw stick.
    yaw_sp: Option<f64>,
    last: Option<Timestamp>,
}

#[derive(Copy, Clone, Debug, PartialEq)]
enum RtlPhase {
    Climb,
    Return,
    Descend,
    Land,
}

/// Snapshot of the vehicle as the estimator would see it.
#[derive(Copy, Clone, Debug, Default)]
struct Estimate {
    pos: Vector3<f64>,
    vel: Vector3<f64>,
    roll: f64,
    pitch: f64,
    yaw: f64,
    /// Body rates FRD, rad/s.
    rates: Vector3<f64>,
    on_ground: bool,
}

/// Land detector stages (MulticopterLandDetector, simplified).
#[derive(Copy, Clone, Debug)]
struct LandDetector {
    ground_contact: bool,
    maybe_landed: bool,
    landed: bool,
    gc_cond_since: Option<Timestamp>,
    ml_cond_since: Option<Timestamp>,
    l_cond_since: Option<Timestamp>,
}

impl LandDetector {
    fn landed_now() -> Self {
        LandDetector {
            ground_contact: true,
            maybe_landed: true,
            landed: true,
            gc_cond_since: None,
            ml_cond_since: None,
            l_cond_since: None,
        }
    }
}

fn hysteresis(cond: bool, since: &mut Option<Timestamp>, now: Timestamp, hold_s: f64) -> bool {
    if !cond {
        *since = None;
        return false;
    }
    let t0 = *since.get_or_insert(now);
    now.secs_since(t0) >= hold_s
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

    /// Whether the local position estimate is valid: with GPS, once aligned; without, while
    /// external vision was fused within EKF2_NOAID_TOUT.
    pub fn local_position_valid(&self) -> bool {
        match &self.hekf {
            None => self.aligned,
            Some(e) => {
                self.aligned
                    && e.valid(self.now.as_secs_f64(), self.p.EKF2_NOAID_TOUT as f64 * 1e-6)
            }
        }
    }

    /// GPS off: the vision fusion counters.
    pub fn vision_stats(&self) -> Option<EvStats> {
        self.hekf.as_ref().map(|e| e.stats())
    }

    fn gps(&self) -> bool {
        self.p.EKF2_GPS_CTRL & 1 != 0
    }

    /// Whether EKF2 has a global position: with GPS fused, or without GPS once a companion
    /// set the origin (vision alone gives a local position only).
    pub fn global_position_valid(&self) -> bool {
        self.aligned
            && (self.gps() || (self.external_origin.is_some() && self.local_position_valid()))
    }

    /// Where the local frame's origin is on Earth: the configured one, or the one a companion
    /// set without GPS.
    fn origin(&self) -> Geodetic {
        self.external_origin.unwrap_or(Geodetic {
            lat_deg: self.sim.origin_lat_deg,
            lon_deg: self.sim.origin_lon_deg,
            alt_m: self.sim.origin_alt_m,
        })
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

    /// Whether manual control is present: a MANUAL_CONTROL younger than COM_RC_LOSS_T.
    pub fn manual_control_present(&self, now: Timestamp) -> bool {
        self.manual
            .is_some_and(|m| now.secs_since(m.at) < self.p.COM_RC_LOSS_T as f64)
    }

    /// Whether the offboard signal is present (a setpoint younger than COM_OF_LOSS_T).
    pub fn offboard_signal(&self, now: Timestamp) -> bool {
        self.offboard.is_some_and(|sp| {
            now.secs_since(sp.at) < self.p.COM_OF_LOSS_T as f64
                && (sp.any_pos() || sp.any_vel() || sp.any_acc())
                && (self.local_position_valid() || !(sp.any_pos() || sp.any_vel()))
        })
    }

    // ----------------------------------------------------------------------------------------
    // Input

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
            MavMessage::SET_GPS_GLOBAL_ORIGIN(g) => {
                // EKF2 takes a companion's origin only while no GNSS sets its own.
                if (g.target_system == 0 || g.target_system == self.sysid) && !self.gps() {
                    self.external_origin = Some(Geodetic {
                        lat_deg: g.latitude as f64 * 1e-7,
                        lon_deg: g.longitude as f64 * 1e-7,
                        alt_m: g.altitude as f64 * 1e-3,
                    });
                }
            }
            MavMessage::MANUAL_CONTROL(m) => {
                if (m.target != 0 && m.target != self.sysid)
                    || !(1..=3).contains(&self.p.COM_RC_IN_MODE)
                {
                    return;
                }
                let first = self.manual.is_none();
                self.manual = Some(ManualInput::from_message(now, m));
                // Commander: manual control before any mode change turns the boot Hold into
                // Position.
                if first && !self.armed && !self.intent_changed && self.nav == NavMode::Hold {
                    self.intent = NavMode::Position;
                    self.set_nav(now, NavMode::Position);
                }
            }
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
            MavMessage::PARAM_REQUEST_LIST(r) => {
                if r.target_system == self.sysid
                    && (r.target_component == self.compid || r.target_component == 0)
                {
                    let out = &mut self.links[link.index()].out;
                    out.push_back(param_hash_message(&self.p));
                    for i in 0..Px4Params::NAMES.len() {
                        out.push_back(param_value_message(&self.p, i));
                    }
                }
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                if r.target_system != self.sysid
                    || !(r.target_component == self.compid || r.target_component == 0)
                {
                    return;
                }
                let reply = if r.param_index >= 0 {
                    let i = r.param_index as usize;
                    (i < Px4Params::NAMES.len()).then(|| param_value_message(&self.p, i))
                } else {
                    let name = r.param_id.to_str().unwrap_or("");
                    if name == "_HASH_CHECK" {
                        Some(param_hash_message(&self.p))
                    } else {
                        Px4Params::NAMES
                            .iter()
                            .position(|n| *n == name)
                            .map(|i| param_value_message(&self.p, i))
                    }
                };
                if let Some(m) = reply {
                    self.links[link.index()].out.push_back(m);
                }
            }
            MavMessage::PARAM_SET(s) => {
                if s.target_system != self.sysid
                    || !(s.target_component == self.compid || s.target_component == 0)
                {
                    return;
                }
                let name = s.param_id.to_str().unwrap_or("");
                if !matches!(
                    s.param_type,
                    MavParamType::MAV_PARAM_TYPE_INT32 | MavParamType::MAV_PARAM_TYPE_REAL32
                ) {
                    return;
                }
                let value = ParamValue::from_wire(s.param_value, s.param_type);
                if self.p.set(name, value)
                    && let Some(i) = Px4Params::NAMES.iter().position(|n| *n == name)
                {
                    let m = param_value_message(&self.p, i);
                    for l in &mut self.links {
                        l.out.push_back(m.clone());
                    }
                }
            }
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

    fn target_ok(&self, sys: u8, comp: u8, cmd: MavCmd) -> bool {
        let comp_free = matches!(
            cmd,
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
                | MavCmd::MAV_CMD_REQUEST_PROTOCOL_VERSION
        );
        (sys == 0 || sys == self.sysid) && (comp_free || comp == 0 || comp == self.compid)
    }

    /// Queues a COMMAND_ACK: on the receiving link only (`local`, the mavlink module's own
    /// commands) or on every link where the sender was seen (Commander's answers).
    fn ack(&mut self, link: LinkId, src: (u32, u8), cmd: MavCmd, result: MavResult, local: bool) {
        // PX4 addresses the ACK to the command's sender (mavlink_main.cpp).
        let m = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: cmd,
            result,
            target_system: src.0.min(255) as u8,
            target_component: src.1,
            ..Default::default()
        });
        for l in &mut self.links {
            if l.id == link || (!local && l.seen.contains(&src)) {
                l.out.push_back(m.clone());
            }
        }
    }

    fn handle_command(
        &mut self,
        now: Timestamp,
        link: LinkId,
        src: (u32, u8),
        cmd: MavCmd,
        p: [f32; 7],
    ) {
        use MavResult::*;
        match cmd {
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let r = self.set_message_interval(now, link, p);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => {
                let m = self.message_interval(link, p[0]);
                self.links[link.index()].out.push_back(m);
                self.ack(link, src, cmd, MAV_RESULT_ACCEPTED, true);
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => {
                let r = self.request_message(now, link, p[0], p[1]);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                let r = self.request_message(now, link, AUTOPILOT_VERSION_DATA::ID as f32, 0.0);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_REQUEST_PROTOCOL_VERSION => {
                let r = self.request_message(now, link, PROTOCOL_VERSION_DATA::ID as f32, 0.0);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_GET_HOME_POSITION => {
                let r = self.request_message(now, link, HOME_POSITION_DATA::ID as f32, 0.0);
                self.ack(link, src, cmd, r, true);
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if let Some(r) = self.cmd_arm_disarm(now, p[0], p[1]) {
                    self.ack(link, src, cmd, r, false);
                }
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                if self.sim.double_ack_set_mode {
                    // The MAVLink module's own ACK, before Commander has judged the command.
                    self.ack(link, src, cmd, MAV_RESULT_ACCEPTED, false);
                }
                if let Some(r) = self.cmd_set_mode(now, src, [p[0], p[1], p[2]]) {
                    self.ack(link, src, cmd, r, false);
                }
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => {
                let r = self.cmd_takeoff(now, src, p[6]);
                self.ack(link, src, cmd, r, false);
            }
            MavCmd::MAV_CMD_NAV_LAND => {
                self.user_mode_change(now, NavMode::Land);
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Landing at current position\t",
                );
                self.ack(link, src, cmd, MAV_RESULT_ACCEPTED, false);
            }
            MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                let r = if self.can_run(NavMode::Return) || !self.armed {
                    // Commander's text comes before the navigator's "RTL: start return ...".
                    self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, "Returning to launch\t");
                    self.user_mode_change(now, NavMode::Return);
                    MAV_RESULT_ACCEPTED
                } else {
                    self.mode_not_available(now, src, NavMode::Return);
                    MAV_RESULT_TEMPORARILY_REJECTED
                };
                self.ack(link, src, cmd, r, false);
            }
            _ => self.ack(link, src, cmd, MAV_RESULT_UNSUPPORTED, false),
        }
    }

    fn cmd_arm_disarm(&mut self, now: Timestamp, p1: f32, p2: f32) -> Option<MavResult> {
        let action = p1.round();
        if action != 0.0 && action != 1.0 {
            let text = format!("Unsupported ARM_DISARM param: {p1:.3}\t");
            self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, &text);
            return None;
        }
        let forced = (p2 - 21196.0).abs() < 0.5;
        if action == 1.0 {
            if self.armed {
                return Some(MavResult::MAV_RESULT_ACCEPTED);
            }
            if !self.can_arm(now) {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "Arming denied: Resolve system health failures first\t",
                );
                let denied = self.health.arm_denied((now.as_micros() / 1000) as u32);
                for l in &mut self.links {
                    l.out.push_back(denied.clone());
                }
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
            if let Some(text) = self.throttle_arming_check(now) {
                self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, text);
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
            self.arm(now);
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "Armed by external command\t",
            );
        } else {
            if !self.armed {
                return Some(MavResult::MAV_RESULT_ACCEPTED);
            }
            if !(forced || self.ld.landed || self.ld.maybe_landed) {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "Disarming denied: not landed\t",
                );
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
            self.disarm(now, "Disarmed by external command\t");
        }
        Some(MavResult::MAV_RESULT_ACCEPTED)
    }

    fn cmd_set_mode(&mut self, now: Timestamp, src: (u32, u8), p: [f32; 3]) -> Option<MavResult> {
        let base = p[0].round() as u32;
        let mode = if base & 1 != 0 {
            NavMode::from_custom(p[1].round() as u32, p[2].round() as u32)
        } else if base & 4 != 0 {
            Ok(NavMode::Mission)
        } else if base & 64 != 0 && base & 8 != 0 {
            Ok(NavMode::Position)
        } else if base & 64 != 0 && base & 16 != 0 {
            Ok(NavMode::Stabilized)
        } else if base & 64 != 0 {
            Ok(NavMode::Manual)
        } else {
            Err("Unsupported base mode")
        };
        let mode = match mode {
            Ok(m) => m,
            Err(text) => {
                self.statustext(
                    now,
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    &format!("{text}\t"),
                );
                return Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
        };
        if !self.armed || mode == NavMode::Land || self.can_run(mode) {
            self.user_mode_change(now, mode);
            Some(MavResult::MAV_RESULT_ACCEPTED)
        } else {
            self.mode_not_available(now, src, mode);
            Some(MavResult::MAV_RESULT_TEMPORARILY_REJECTED)
        }
    }

    fn cmd_takeoff(&mut self, now: Timestamp, src: (u32, u8), alt_amsl: f32) -> MavResult {
        if self.armed && !self.can_run(NavMode::Takeoff) {
            self.mode_not_available(now, src, NavMode::Takeoff);
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        self.pending_takeoff_amsl = alt_amsl as f64;
        self.user_mode_change(now, NavMode::Takeoff);
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// "Switching to %s is currently not available", only for compid 190 senders, 1/s at most.
    fn mode_not_available(&mut self, now: Timestamp, src: (u32, u8), mode: NavMode) {
        if src.1 != 190 {
            return;
        }
        if self.mode_text_at.is_some_and(|t| now.secs_since(t) < 1.0) {
            return;
        }
        self.mode_text_at = Some(now);
        let text = format!("Switching to {} is currently not available\t", mode.name());
        self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, &text);
    }

    fn handle_setpoint(&mut self, now: Timestamp, sp: &SET_POSITION_TARGET_LOCAL_NED_DATA) {
        if !((sp.target_system == 0 || sp.target_system == self.sysid)
            && (sp.target_component == 0 || sp.target_component == self.compid))
        {
            return;
        }
        let m = sp.type_mask.bits();
        let pick = |bit: u16, v: f32| {
            if m & bit != 0 { f64::NAN } else { v as f64 }
        };
        let (pos, vel, acc) = match sp.coordinate_frame {
            MavFrame::MAV_FRAME_LOCAL_NED => (
                Vector3::new(pick(1, sp.x), pick(2, sp.y), pick(4, sp.z)),
                Vector3::new(pick(8, sp.vx), pick(16, sp.vy), pick(32, sp.vz)),
                Vector3::new(pick(64, sp.afx), pick(128, sp.afy), pick(256, sp.afz)),
            ),
            MavFrame::MAV_FRAME_BODY_NED => {
                let yaw_ned = yaw_enu_to_ned(self.est.yaw);
                let vel = if m & (8 | 16 | 32) != 0 {
                    Vector3::repeat(f64::NAN)
                } else {
                    let (n, e) = body_to_map_2d(yaw_ned, sp.vx as f64, sp.vy as f64);
                    Vector3::new(n, e, sp.vz as f64)
                };
                let acc_b = Vector3::new(pick(64, sp.afx), pick(128, sp.afy), pick(256, sp.afz));
                let acc = if acc_b.iter().all(|v| v.is_finite()) {
                    self.body_to_ned_rotation() * acc_b
                } else {
                    Vector3::repeat(f64::NAN)
                };
                (Vector3::repeat(f64::NAN), vel, acc)
            }
            other => {
                let text = format!(
                    "SET_POSITION_TARGET_LOCAL_NED coordinate frame {} unsupported",
                    other as u32
                );
                self.statustext(now, MavSeverity::MAV_SEVERITY_CRITICAL, &text);
                return;
            }
        };
        let set = OffboardSetpoint {
            at: now,
            pos,
            vel,
            acc,
            yaw: pick(1024, sp.yaw),
            yaw_rate: pick(2048, sp.yaw_rate),
        };
        if m & 512 != 0 && set.any_acc() {
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "SET_POSITION_TARGET_LOCAL_NED force not supported",
            );
            return;
        }
        if !(set.any_pos() || set.any_vel() || set.any_acc()) {
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "SET_POSITION_TARGET_LOCAL_NED invalid",
            );
            return;
        }
        self.offboard = Some(set);
    }

    /// External vision (EKF2 with EKF2_EV_CTRL bit 0): ODOMETRY's horizontal position, in
    /// MAV_FRAME_LOCAL_NED, fused when GPS is off. Position variance from the message
    /// (EKF2_EV_NOISE_MD 0) floored by EKF2_EVP_NOISE², or the parameter alone.
    fn handle_odometry(&mut self, now: Timestamp, o: &ODOMETRY_DATA) {
        if self.p.EKF2_EV_CTRL & 1 == 0
            || o.frame_id != MavFrame::MAV_FRAME_LOCAL_NED
            || (o.quality as i32) < self.p.EKF2_EV_QMIN
            || !(o.x.is_finite() && o.y.is_finite())
        {
            return;
        }
        let floor = (self.p.EKF2_EVP_NOISE as f64).powi(2);
        let msg_var = (o.pose_covariance[0] as f64).max(o.pose_covariance[6] as f64);
        let var = if self.p.EKF2_EV_NOISE_MD == 0 && msg_var.is_finite() {
            msg_var.max(floor)
        } else {
            floor
        };
        // When the pose was: the companion's stamp on PX4's clock once TIMESYNC converged,
        // the arrival time before, less EKF2_EV_DELAY. EKF2 fuses it at that time on its
        // delayed horizon; the stand-in's estimate is at `now`, so the pose is moved on by the
        // estimated velocity. A pose from outside EKF2's buffer (half a second) is dropped.
        let now_us = now.as_micros();
        let at_us = self.timesync.sync_stamp(o.time_usec, now_us) as f64
            - self.p.EKF2_EV_DELAY as f64 * 1000.0;
        let age_s = (now_us as f64 - at_us) * 1e-6;
        if !(-0.05..=0.5).contains(&age_s) {
            return;
        }
        let z =
            ned_to_enu(Vector3::new(o.x as f64, o.y as f64, 0.0)).xy() + self.est.vel.xy() * age_s;
        let gate = self.p.EKF2_EVP_GATE as f64;
        let Some(e) = &mut self.hekf else {
            return;
        };
        let r = e.fuse_position(now.as_secs_f64(), z, var, gate, o.reset_counter);
        if r != EvFusion::Rejected {
            self.est.pos.x = e.position().x;
            self.est.pos.y = e.position().y;
        }
    }

    fn body_to_ned_rotation(&self) -> Rotation3<f64> {
        let (r, p) = attitude_flu_to_frd(self.est.roll, self.est.pitch);
        Rotation3::from_euler_angles(r, p, yaw_enu_to_ned(self.est.yaw))
    }

    // ----------------------------------------------------------------------------------------
    // Commander

    fn can_run(&self, mode: NavMode) -> bool {
        if self.crashed {
            return false;
        }
        match mode {
            // Multicopter Hold and Return need a global position (commander's
            // ModeUtil/mode_requirements.cpp): without GPS there is none.
            NavMode::Hold => self.local_position_valid() && self.global_position_valid(),
            NavMode::Takeoff => self.local_position_valid(),
            NavMode::Return => {
                self.local_position_valid() && self.global_position_valid() && self.home.is_some()
            }
            NavMode::Land | NavMode::Termination => true,
            NavMode::Offboard => self.offboard_signal(self.now),
            NavMode::Mission => false,
            NavMode::Position => {
                self.manual_control_present(self.now) && self.local_position_valid()
            }
            m if m.needs_manual_control() => self.manual_control_present(self.now),
            _ => false,
        }
    }

    fn can_arm(&self, now: Timestamp) -> bool {
        let mode_ok = match self.nav {
            NavMode::Offboard => self.offboard_signal(now),
            m if m.prevents_arming() => false,
            m => self.can_run(m),
        };
        self.aligned && !self.crashed && mode_ok
    }

    /// The manual-control arming check: the throttle must be low (a climb-rate mode: at most a
    /// little above centre) when manual control is present in a manual mode.
    fn throttle_arming_check(&self, now: Timestamp) -> Option<&'static str> {
        let m = self.manual.filter(|_| self.manual_control_present(now))?;
        match self.nav {
            NavMode::Position | NavMode::Altitude if m.throttle > 0.2 => {
                Some("Arming denied: throttle above center\t")
            }
            NavMode::Manual | NavMode::Stabilized | NavMode::Acro if m.throttle > -0.6 => {
                Some("Arming denied: high throttle\t")
            }
            _ => None,
        }
    }

    fn arm(&mut self, now: Timestamp) {
        self.man_ctl = ManualCtl::default();
        self.armed = true;
        self.armed_at = now;
        self.takeoff_since_arming = false;
        self.landed_since = now;
        self.tko_ramp_start = None;
        if self.p.COM_HOME_EN != 0 {
            self.home = Some((self.est.pos, self.est.yaw));
        }
    }

    fn disarm(&mut self, now: Timestamp, text: &str) {
        self.armed = false;
        self.failsafe = false;
        self.tko_ramp_start = None;
        self.ld = LandDetector::landed_now();
        if !text.is_empty() {
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, text);
        }
        // The mode reverts to the last user intention that neither prevents arming nor is Takeoff.
        self.set_nav(now, self.intent);
    }

    /// A user-requested mode change (already judged allowed).
    fn user_mode_change(&mut self, now: Timestamp, mode: NavMode) {
        self.failsafe = false;
        self.intent_changed = true;
        if !mode.prevents_arming() && mode != NavMode::Takeoff {
            self.intent = mode;
        }
        self.set_nav(now, mode);
    }

    fn set_nav(&mut self, now: Timestamp, mode: NavMode) {
        let prev = self.nav;
        self.nav = mode;
        match mode {
            NavMode::Hold if prev != NavMode::Takeoff => {
                self.hold_target = (self.est.pos, self.est.yaw);
            }
            NavMode::Takeoff => self.enter_takeoff(now),
            NavMode::Land => {
                // PX4 does not stop first: it lands at a point ahead, as far as it brakes.
                let v = self.est.vel.xy();
                let speed = v.norm();
                let ahead = if speed > 1e-6 {
                    v / speed
                        * (self.sim.land_brake_lag_s * speed
                            + speed * speed / (2.0 * self.sim.land_brake_decel_m_s2))
                } else {
                    v
                };
                self.land_xy = (
                    self.est.pos.x + ahead.x,
                    self.est.pos.y + ahead.y,
                    self.est.yaw,
                );
            }
            NavMode::Return => self.enter_rtl(now),
            NavMode::Offboard => self.tko_ramp_start = None,
            m if m.needs_manual_control() && m != prev => self.man_ctl = ManualCtl::default(),
            _ => {}
        }
    }

    fn enter_takeoff(&mut self, now: Timestamp) {
        let home_z = self.home.map_or(0.0, |h| h.0.z);
        let amsl = self.pending_takeoff_amsl;
        let target = if amsl.is_finite() {
            amsl - self.sim.origin_alt_m
        } else {
            let text = format!(
                "Using default takeoff altitude: {:.1} m\t",
                self.p.MIS_TAKEOFF_ALT
            );
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, &text);
            home_z + self.p.MIS_TAKEOFF_ALT as f64
        };
        if target < self.est.pos.z {
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "Already higher than takeoff altitude\t",
            );
        }
        self.takeoff_alt = target.max(self.est.pos.z);
        self.hold_target = (
            Vector3::new(self.est.pos.x, self.est.pos.y, self.takeoff_alt),
            self.est.yaw,
        );
        self.tko_ramp_start = None;
    }

    fn enter_rtl(&mut self, now: Timestamp) {
        let (home, _) = self.home.unwrap_or((self.est.pos, self.est.yaw));
        let dist = (self.est.pos.xy() - home.xy()).norm();
        let ret = self.p.RTL_RETURN_ALT as f64;
        let desc = self.p.RTL_DESCEND_ALT as f64;
        let cone = self.p.RTL_CONE_ANG as f64;
        let needed = if cone > 0.0 {
            (dist / cone.to_radians().tan()).clamp(desc.min(ret), ret)
        } else {
            ret
        };
        let rel = (self.est.pos.z - home.z).max(needed);
        self.rtl_alt = home.z + rel;
        self.rtl_phase = RtlPhase::Climb;
        let text = format!(
            "RTL: start return at {} m ({} m above destination)\t",
            (self.sim.origin_alt_m + self.rtl_alt).ceil() as i64,
            rel.ceil() as i64
        );
        self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, &text);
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

    /// Moves a target from the estimate's frame to the truth's: positions by the position
    /// error, velocities by the velocity error (horizontal only; the altitude is the truth).
    fn to_truth(&self, t: ControlTarget) -> ControlTarget {
        if self.hekf.is_none() {
            return t;
        }
        let dp = self.est.pos.xy() - self.truth_xy.0;
        let dv = self.est.vel.xy() - self.truth_xy.1;
        let shift = |v: Vector3<f64>, d: Vector2<f64>| Vector3::new(v.x - d.x, v.y - d.y, v.z);
        match t {
            ControlTarget::Idle => t,
            ControlTarget::Position { position, yaw } => ControlTarget::Position {
                position: shift(position, dp),
                yaw,
            },
            ControlTarget::Velocity { velocity, yaw } => ControlTarget::Velocity {
                velocity: shift(velocity, dv),
                yaw,
            },
            ControlTarget::PositionVelocity {
                position,
                velocity,
                yaw,
            } => ControlTarget::PositionVelocity {
                position: shift(position, dp),
                velocity: shift(velocity, dv),
                yaw,
            },
        }
    }

    fn observe(&mut self, now: Timestamp, v: &Vehicle) {
        let (r, p) = attitude_flu_to_frd(v.roll, v.pitch);
        let y = yaw_enu_to_ned(v.yaw);
        if let Some((t, r0, p0, y0)) = self.prev_att {
            let dt = now.secs_since(t);
            if dt > 1e-6 {
                self.est.rates = Vector3::new(
                    wrap_pi(r - r0) / dt,
                    wrap_pi(p - p0) / dt,
                    wrap_pi(y - y0) / dt,
                );
                self.prev_att = Some((now, r, p, y));
            }
        } else {
            self.prev_att = Some((now, r, p, y));
        }
        self.est.pos = v.position;
        self.est.vel = v.velocity;
        self.truth_xy = (v.position.xy(), v.velocity.xy());
        if !self.gps() {
            let true_accel = match self.prev_vel {
                Some((t, v0)) if now > t => (v.velocity.xy() - v0) / now.secs_since(t),
                _ => Vector2::zeros(),
            };
            let dt = self
                .prev_vel
                .map_or(0.0, |(t, _)| now.secs_since(t).max(0.0));
            self.prev_vel = Some((now, v.velocity.xy()));
            let cfg = self.sim.dead_reckoning.clone();
            let e = self
                .hekf
                .get_or_insert_with(|| HorizontalEstimator::new(cfg, v.position.xy()));
            e.predict(dt, true_accel);
            if v.on_ground && self.ld.landed {
                e.fuse_zero_velocity();
            }
            self.est.pos.x = e.position().x;
            self.est.pos.y = e.position().y;
            self.est.vel.x = e.velocity().x;
            self.est.vel.y = e.velocity().y;
        } else if let Some((dp, dv)) = self.gps_error(now) {
            self.est.pos.x += dp.x;
            self.est.pos.y += dp.y;
            self.est.vel.x += dv.x;
            self.est.vel.y += dv.y;
        }
        self.est.roll = v.roll;
        self.est.pitch = v.pitch;
        self.est.yaw = wrap_pi(v.yaw + self.yaw_error(now));
        self.est.on_ground = v.on_ground;
        self.have_vehicle = true;
        if v.crashed && !self.crashed {
            self.crash(now, "hard touchdown");
        }
    }

    /// The estimator's GPS position and velocity error now, None when it is off (see
    /// [`Px4Sim::gps_velocity_error_mps`]).
    fn gps_error(&mut self, now: Timestamp) -> Option<(Vector2<f64>, Vector2<f64>)> {
        let sigma = self.sim.gps_velocity_error_mps;
        if sigma.is_nan() || sigma <= 0.0 {
            return None;
        }
        let mut normal = || standard_normal(&mut self.gps_rng);
        let (p, u) = match self.gps_err {
            // Start in the stationary state of the velocity error, with no position error yet
            // (the EKF has just aligned on the ground).
            None => (
                Vector2::zeros(),
                Vector2::new(sigma * normal(), sigma * normal()),
            ),
            Some((p, u, t)) => {
                let dt = now.secs_since(t).max(0.0);
                let a = (-dt / self.sim.gps_velocity_error_tau_s.max(1e-3)).exp();
                let k = sigma * (1.0 - a * a).sqrt();
                let u2 = Vector2::new(a * u.x + k * normal(), a * u.y + k * normal());
                let b = (-dt / self.sim.gps_position_error_tau_s.max(1e-3)).exp();
                (b * p + u2 * dt, u2)
            }
        };
        self.gps_err = Some((p, u, now));
        Some((p, u))
    }

    /// The estimator's heading error now (see [`Px4Sim::yaw_error_sigma_rad`]).
    fn yaw_error(&mut self, now: Timestamp) -> f64 {
        let sigma = self.sim.yaw_error_sigma_rad;
        if sigma.is_nan() || sigma <= 0.0 {
            return self.sim.yaw_error_bias_rad;
        }
        let mut normal = || standard_normal(&mut self.yaw_rng);
        let e = match self.yaw_err {
            None => sigma * normal(),
            Some((e, t)) => {
                let a = (-now.secs_since(t).max(0.0) / self.sim.yaw_error_tau_s.max(1e-3)).exp();
                a * e + sigma * (1.0 - a * a).sqrt() * normal()
            }
        };
        self.yaw_err = Some((e, now));
        e + self.sim.yaw_error_bias_rad
    }

    /// PX4's health and arming-check report: sent on every link when the failing checks change
    /// (see [`super::health`]), and the event sequence at 0.2 Hz.
    fn report_health(&mut self, now: Timestamp) {
        use super::health::{Check, LEVEL_ERROR, LEVEL_INFO, LEVEL_WARNING, groups};
        let mut checks = Vec::new();
        let mut fail = |name, modes, component, level| {
            checks.push(Check {
                name,
                modes,
                component,
                level,
            })
        };
        if !self.local_position_valid() {
            fail(
                "check_modes_local_pos",
                groups::LOCAL_POSITION,
                0x11,
                LEVEL_ERROR,
            );
        }
        if !self.global_position_valid() {
            fail(
                "check_modes_global_pos",
                groups::GLOBAL_POSITION,
                0x18,
                LEVEL_ERROR,
            );
        }
        fail("check_modes_mission", groups::MISSION, 0x14, LEVEL_INFO);
        if !self.offboard_signal(now) {
            fail(
                "check_modes_offboard_signal",
                groups::OFFBOARD,
                0x14,
                LEVEL_ERROR,
            );
        }
        if !self.manual_control_present(now) {
            fail(
                "check_modes_manual_control",
                groups::ALL,
                0x07,
                LEVEL_WARNING,
            );
        }
        if self.gcs_lost || self.gcs_hb_at.is_none() {
            fail("check_rc_dl_no_dllink", groups::ALL, 0x0c, LEVEL_INFO);
        }
        let boot_ms = (now.as_micros() / 1000) as u32;
        let events = self.health.update(boot_ms, checks);
        if now >= self.next_event_sequence_at {
            self.next_event_sequence_at = now + std::time::Duration::from_secs(5);
            let seq = MavMessage::CURRENT_EVENT_SEQUENCE(CURRENT_EVENT_SEQUENCE_DATA {
                sequence: self.health.last_sequence(),
                flags: MavEventCurrentSequenceFlags::empty(),
            });
            for l in &mut self.links {
                l.out.push_back(seq.clone());
            }
        }
        for l in &mut self.links {
            l.out.extend(events.iter().cloned());
        }
    }

    fn links_health(&mut self, now: Timestamp) {
        if let Some(t) = self.onboard_hb_at
            && !self.onboard_lost
            && now.secs_since(t) > self.p.COM_OBC_LOSS_T as f64
        {
            self.onboard_lost = true;
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Connection to mission computer lost\t",
            );
        }
        if let Some(t) = self.gcs_hb_at
            && !self.gcs_lost
            && now.secs_since(t) > self.p.COM_DL_LOSS_T as f64
        {
            self.gcs_lost = true;
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "Connection to ground station lost\t",
            );
        }
    }

    fn land_detector(&mut self, now: Timestamp) {
        let was_landed = self.ld.landed;
        if !self.armed {
            self.ld = LandDetector::landed_now();
        } else {
            let stage = self.p.LNDMC_TRIG_TIME as f64 / 3.0;
            let v = self.est.vel;
            // Without a valid horizontal velocity PX4 counts horizontal movement as "not
            // known", not as moving (MulticopterLandDetector::_get_ground_contact_state): a
            // vehicle that lost its position source still lands and disarms.
            let horizontal_movement =
                self.local_position_valid() && v.xy().norm() >= self.p.LNDMC_XY_VEL_MAX as f64;
            let low_thrust_contact = self.est.on_ground
                && v.z.abs() < self.p.LNDMC_Z_VEL_MAX as f64
                && !horizontal_movement;
            let descend_cmd = self
                .target
                .commanded_vz()
                .is_some_and(|vz| -vz >= 1.1 * self.p.LNDMC_Z_VEL_MAX as f64);
            // Not flying a setpoint (idle on the ground) counts as low thrust, too.
            let idle = matches!(self.target, ControlTarget::Idle) && self.est.on_ground;
            let gc_cond = idle
                || (low_thrust_contact && (descend_cmd || self.ld.maybe_landed || self.ld.landed));
            self.ld.ground_contact = hysteresis(gc_cond, &mut self.ld.gc_cond_since, now, stage);
            let ml_cond = self.ld.ground_contact && low_thrust_contact;
            self.ld.maybe_landed =
                idle || hysteresis(ml_cond, &mut self.ld.ml_cond_since, now, stage);
            let l_cond = self.ld.maybe_landed;
            self.ld.landed = idle || hysteresis(l_cond, &mut self.ld.l_cond_since, now, stage);
            if !gc_cond {
                self.ld.maybe_landed = false;
                self.ld.landed = false;
            }
        }
        if self.armed && was_landed && !self.ld.landed {
            self.takeoff_since_arming = true;
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, "Takeoff detected\t");
            if self.p.COM_HOME_EN != 0 {
                self.home = Some((self.est.pos, self.est.yaw));
            }
        } else if self.armed && !was_landed && self.ld.landed {
            self.statustext(now, MavSeverity::MAV_SEVERITY_INFO, "Landing detected\t");
        }
        if self.ld.landed != was_landed {
            self.landed_since = now;
        }
    }

    /// NAV_RCL_ACT as a mode (`None`: disarm).
    fn rc_loss_action(&self) -> Option<NavMode> {
        match self.p.NAV_RCL_ACT {
            1 => Some(NavMode::Hold),
            2 => Some(NavMode::Return),
            3 => Some(NavMode::Land),
            5 => Some(NavMode::Termination),
            6 => None, // disarm
            _ => Some(NavMode::Hold),
        }
    }

    fn offboard_failsafe(&mut self, now: Timestamp) {
        let manual = self.manual_control_present(now);
        let action = match self.p.COM_OBL_RC_ACT {
            0 if manual => Some(NavMode::Position),
            1 if manual => Some(NavMode::Altitude),
            2 if manual => Some(NavMode::Stabilized),
            0..=2 => self.rc_loss_action(),
            3 => Some(NavMode::Return),
            4 => Some(NavMode::Land),
            5 => Some(NavMode::Hold),
            6 => Some(NavMode::Termination),
            7 => None,
            _ => Some(NavMode::Land),
        };
        self.apply_failsafe(now, action);
    }

    /// Manual control lost in a mode that needs it: NAV_RCL_ACT (0 = no action).
    fn manual_loss_failsafe(&mut self, now: Timestamp) {
        if self.p.NAV_RCL_ACT == 0 {
            return;
        }
        let action = self.rc_loss_action();
        self.apply_failsafe(now, action);
    }

    /// Enters a failsafe action: a mode, or `None` to disarm.
    fn apply_failsafe(&mut self, now: Timestamp, action: Option<NavMode>) {
        self.failsafe = true;
        self.statustext(
            now,
            MavSeverity::MAV_SEVERITY_CRITICAL,
            "Failsafe activated\t",
        );
        match action {
            // Return needs home; Hold needs a position: fall back to Land as PX4 does.
            Some(m) if self.can_run(m) => self.set_nav(now, m),
            Some(_) => self.set_nav(now, NavMode::Land),
            None => self.disarm(now, ""),
        }
        if self.nav == NavMode::Termination && self.armed {
            self.armed = false;
        }
    }

    fn land_speed(&self, height: f64) -> f64 {
        let slow = self.p.MPC_LAND_SPEED as f64;
        let fast = (self.p.MPC_Z_V_AUTO_DN as f64).max(slow);
        let (a1, a2) = (self.p.MPC_LAND_ALT1 as f64, self.p.MPC_LAND_ALT2 as f64);
        if height <= a2 || a1 <= a2 {
            slow
        } else if height >= a1 {
            fast
        } else {
            slow + (fast - slow) * (height - a2) / (a1 - a2)
        }
    }

    fn land_target(&self, x: f64, y: f64, yaw: f64) -> ControlTarget {
        if self.ld.landed {
            return ControlTarget::Idle;
        }
        let home_z = self.home.map_or(0.0, |h| h.0.z);
        let vz = -self.land_speed(self.est.pos.z - home_z);
        if !self.local_position_valid() {
            // Descend: no horizontal position, only the (dead-reckoned) velocity held at zero.
            return ControlTarget::PositionVelocity {
                position: Vector3::repeat(f64::NAN),
                velocity: Vector3::new(0.0, 0.0, vz),
                yaw: Some(yaw),
            };
        }
        ControlTarget::PositionVelocity {
            position: Vector3::new(x, y, f64::NAN),
            velocity: Vector3::new(f64::NAN, f64::NAN, vz),
            yaw: Some(yaw),
        }
    }

    /// The takeoff ramp: None while spooling up, else the climb-rate cap (m/s).
    fn takeoff_ramp(&mut self, now: Timestamp, climb_speed: f64) -> Option<f64> {
        if now.secs_since(self.armed_at) < self.p.COM_SPOOLUP_TIME as f64 {
            return None;
        }
        let start = *self.tko_ramp_start.get_or_insert(now);
        let t = self.p.MPC_TKO_RAMP_T as f64;
        let frac = if t > 0.0 {
            (now.secs_since(start) / t).clamp(0.0, 1.0)
        } else {
            1.0
        };
        Some(climb_speed * frac.max(0.02))
    }

    fn navigate(&mut self, now: Timestamp) -> ControlTarget {
        if !self.armed {
            return ControlTarget::Idle;
        }
        match self.nav {
            NavMode::Takeoff => {
                if self.est.pos.z >= self.takeoff_alt - self.p.NAV_MC_ALT_RAD as f64 {
                    // Commander forces Hold on completion, at the takeoff setpoint.
                    self.intent = NavMode::Hold;
                    self.set_nav(now, NavMode::Hold);
                    return ControlTarget::Position {
                        position: self.hold_target.0,
                        yaw: Some(self.hold_target.1),
                    };
                }
                let Some(cap) = self.takeoff_ramp(now, self.p.MPC_TKO_SPEED as f64) else {
                    return ControlTarget::Idle;
                };
                let vz = (TAKEOFF_Z_GAIN * (self.takeoff_alt - self.est.pos.z)).min(cap);
                let (p, yaw) = self.hold_target;
                ControlTarget::PositionVelocity {
                    position: Vector3::new(p.x, p.y, f64::NAN),
                    velocity: Vector3::new(f64::NAN, f64::NAN, vz),
                    yaw: Some(yaw),
                }
            }
            NavMode::Hold => {
                if self.ld.landed {
                    ControlTarget::Idle
                } else {
                    ControlTarget::Position {
                        position: self.hold_target.0,
                        yaw: Some(self.hold_target.1),
                    }
                }
            }
            NavMode::Land => {
                let (x, y, yaw) = self.land_xy;
                self.land_target(x, y, yaw)
            }
            NavMode::Return => self.rtl_target(now),
            NavMode::Offboard => self.offboard_target(now),
            NavMode::Termination => ControlTarget::Idle,
            NavMode::Position => self.manual_target(now, true),
            NavMode::Altitude | NavMode::Manual | NavMode::Stabilized | NavMode::Acro => {
                self.manual_target(now, false)
            }
            NavMode::Mission => ControlTarget::Position {
                position: self.est.pos,
                yaw: Some(self.est.yaw),
            },
        }
    }

    /// The manual modes (FlightTaskManualPosition / ManualAltitude, simplified): sticks in the
    /// body frame give a horizontal velocity (up to min(MPC_VEL_MANUAL, MPC_XY_VEL_MAX)), the
    /// throttle a climb rate (MPC_Z_VEL_MAX_UP/DN), the yaw stick a yaw rate (MPC_MAN_Y_MAX),
    /// each shaped by the deadzone and expo. Centred sticks lock the altitude and, with
    /// `position_lock` (Position mode), the position once slower than MPC_HOLD_MAX_XY/Z.
    /// On the ground a throttle above centre takes off through the spool-up and the ramp.
    fn manual_target(&mut self, now: Timestamp, position_lock: bool) -> ControlTarget {
        let p = &self.p;
        let dt = self
            .man_ctl
            .last
            .map_or(0.0, |t| now.secs_since(t).clamp(0.0, 0.1));
        self.man_ctl.last = Some(now);
        // Lost sticks read as centred (the loss failsafe takes over).
        let m = self
            .manual
            .filter(|_| self.manual_control_present(now))
            .unwrap_or(ManualInput {
                throttle: 0.0,
                ..ManualInput::default()
            });
        let dz = p.MAN_DEADZONE as f64;
        let fwd = stick_expo_deadzone(m.pitch, p.MPC_XY_MAN_EXPO as f64, dz);
        let right = stick_expo_deadzone(m.roll, p.MPC_XY_MAN_EXPO as f64, dz);
        let climb = stick_expo_deadzone(m.throttle, p.MPC_Z_MAN_EXPO as f64, dz);
        let yaw_stick = stick_expo_deadzone(m.yaw, p.MPC_YAW_EXPO as f64, dz);
        let (up, down) = (p.MPC_Z_VEL_MAX_UP as f64, p.MPC_Z_VEL_MAX_DN as f64);
        let vz_sp = if climb >= 0.0 {
            climb * up
        } else {
            climb * down
        };
        let vmax = (p.MPC_VEL_MANUAL as f64).min(p.MPC_XY_VEL_MAX as f64);
        let (hold_xy_max, hold_z_max) = (p.MPC_HOLD_MAX_XY as f64, p.MPC_HOLD_MAX_Z as f64);
        let ramp_t = p.MPC_TKO_RAMP_T as f64;
        // Yaw stick right = clockwise = ENU heading decreasing; the setpoint stays within
        // MANUAL_YAW_LEAD_RAD of the heading.
        let max_rate = (p.MPC_MAN_Y_MAX as f64).to_radians();
        let ysp = self.man_ctl.yaw_sp.unwrap_or(self.est.yaw) - yaw_stick * max_rate * dt;
        let lead = wrap_pi(ysp - self.est.yaw).clamp(-MANUAL_YAW_LEAD_RAD, MANUAL_YAW_LEAD_RAD);
        let ysp = wrap_pi(self.est.yaw + lead);
        self.man_ctl.yaw_sp = Some(ysp);

        if self.ld.landed && vz_sp <= 0.0 {
            // On the ground with the throttle low: idle, and the next takeoff ramps again.
            self.tko_ramp_start = None;
            self.man_ctl = ManualCtl {
                last: Some(now),
                ..ManualCtl::default()
            };
            return ControlTarget::Idle;
        }
        if self.ld.landed
            || self
                .tko_ramp_start
                .is_some_and(|t| now.secs_since(t) < ramp_t)
        {
            let Some(cap) = self.takeoff_ramp(now, up) else {
                return ControlTarget::Idle;
            };
            let (hx, hy) = *self
                .man_ctl
                .hold_xy
                .get_or_insert((self.est.pos.x, self.est.pos.y));
            self.man_ctl.hold_z = None;
            return ControlTarget::PositionVelocity {
                position: Vector3::new(hx, hy, f64::NAN),
                velocity: Vector3::new(f64::NAN, f64::NAN, vz_sp.min(cap)),
                yaw: Some(ysp),
            };
        }

        let nan = f64::NAN;
        let (s, c) = self.est.yaw.sin_cos();
        let (mut pos, mut vel) = (Vector3::repeat(nan), Vector3::repeat(nan));
        if fwd != 0.0 || right != 0.0 || !position_lock {
            // Body FLU: forward (cos, sin), right (sin, -cos).
            self.man_ctl.hold_xy = None;
            vel.x = vmax * (fwd * c + right * s);
            vel.y = vmax * (fwd * s - right * c);
        } else {
            if self.man_ctl.hold_xy.is_none() && self.est.vel.xy().norm() < hold_xy_max {
                self.man_ctl.hold_xy = Some((self.est.pos.x, self.est.pos.y));
            }
            match self.man_ctl.hold_xy {
                Some((hx, hy)) => (pos.x, pos.y) = (hx, hy),
                None => (vel.x, vel.y) = (0.0, 0.0),
            }
        }
        if climb != 0.0 {
            self.man_ctl.hold_z = None;
            vel.z = vz_sp;
        } else {
            if self.man_ctl.hold_z.is_none() && self.est.vel.z.abs() < hold_z_max {
                self.man_ctl.hold_z = Some(self.est.pos.z);
            }
            match self.man_ctl.hold_z {
                Some(hz) => pos.z = hz,
                None => vel.z = 0.0,
            }
        }
        ControlTarget::PositionVelocity {
            position: pos,
            velocity: vel,
            yaw: Some(ysp),
        }
    }

    fn rtl_target(&mut self, now: Timestamp) -> ControlTarget {
        let (home, home_yaw) = self.home.unwrap_or((self.est.pos, self.est.yaw));
        let pos = self.est.pos;
        if self.rtl_phase == RtlPhase::Climb && pos.z >= self.rtl_alt - RTL_ALT_ACCEPT_M {
            self.rtl_phase = RtlPhase::Return;
        }
        if self.rtl_phase == RtlPhase::Return && (pos.xy() - home.xy()).norm() < RTL_XY_ACCEPT_M {
            self.rtl_phase = RtlPhase::Descend;
        }
        let descend_z = home.z + self.p.RTL_DESCEND_ALT as f64;
        if self.rtl_phase == RtlPhase::Descend
            && (self.rtl_alt <= descend_z || pos.z <= descend_z + RTL_ALT_ACCEPT_M)
        {
            self.rtl_phase = RtlPhase::Land;
            self.statustext(
                now,
                MavSeverity::MAV_SEVERITY_INFO,
                "RTL: land at destination\t",
            );
        }
        match self.rtl_phase {
            RtlPhase::Climb => ControlTarget::Position {
                position: Vector3::new(self.land_xy.0, self.land_xy.1, self.rtl_alt),
                yaw: Some(self.land_xy.2),
            },
            RtlPhase::Return => ControlTarget::Position {
                position: Vector3::new(home.x, home.y, self.rtl_alt),
                yaw: None,
            },
            RtlPhase::Descend => ControlTarget::Position {
                position: Vector3::new(home.x, home.y, descend_z.min(self.rtl_alt)),
                yaw: Some(home_yaw),
            },
            RtlPhase::Land => self.land_target(home.x, home.y, home_yaw),
        }
    }

    fn offboard_target(&mut self, now: Timestamp) -> ControlTarget {
        let Some(sp) = self.offboard else {
            return ControlTarget::Position {
                position: self.est.pos,
                yaw: Some(self.est.yaw),
            };
        };
        let pos = ned_to_enu(sp.pos);
        let vel = ned_to_enu(sp.vel);
        let acc = ned_to_enu(sp.acc);
        let yaw = if sp.yaw.is_finite() {
            self.yaw_rate_sp = None;
            Some(yaw_ned_to_enu(sp.yaw))
        } else if sp.yaw_rate.is_finite() {
            // A yaw-rate setpoint is flown as a heading that moves at that rate.
            let current = yaw_enu_to_ned(self.est.yaw);
            let (y0, t0) = self.yaw_rate_sp.unwrap_or((current, now));
            let y = wrap_pi(y0 + sp.yaw_rate * now.secs_since(t0).max(0.0));
            self.yaw_rate_sp = Some((y, now));
            Some(yaw_ned_to_enu(y))
        } else {
            self.yaw_rate_sp = None;
            None
        };
        if self.ld.landed {
            let want_takeoff = self.offboard_signal(now)
                && ((pos.z.is_finite() && pos.z > self.est.pos.z)
                    || (vel.z.is_finite() && vel.z > 0.0)
                    || (acc.z.is_finite() && acc.z > 0.0));
            if !want_takeoff && self.tko_ramp_start.is_none() {
                return ControlTarget::Idle;
            }
        }
        let ramping = self
            .tko_ramp_start
            .is_none_or(|t| now.secs_since(t) < self.p.MPC_TKO_RAMP_T as f64);
        if self.ld.landed || (ramping && self.tko_ramp_start.is_some()) {
            let Some(cap) = self.takeoff_ramp(now, self.p.MPC_Z_VEL_MAX_UP as f64) else {
                return ControlTarget::Idle;
            };
            let vz = if pos.z.is_finite() {
                TAKEOFF_Z_GAIN * (pos.z - self.est.pos.z)
            } else if vel.z.is_finite() {
                vel.z
            } else {
                cap
            };
            return ControlTarget::PositionVelocity {
                position: Vector3::new(pos.x, pos.y, f64::NAN),
                velocity: Vector3::new(vel.x, vel.y, vz.min(cap)),
                yaw,
            };
        }
        let all = |v: &Vector3<f64>| v.iter().all(|c| c.is_finite());
        let none = |v: &Vector3<f64>| v.iter().all(|c| !c.is_finite());
        if all(&pos) && none(&vel) {
            ControlTarget::Position { position: pos, yaw }
        } else if none(&pos) && all(&vel) {
            ControlTarget::Velocity { velocity: vel, yaw }
        } else {
            ControlTarget::PositionVelocity {
                position: pos,
                velocity: vel,
                yaw,
            }
        }
    }

    fn auto_disarm(&mut self, now: Timestamp) {
        if !self.armed || !self.ld.landed {
            return;
        }
        let landed_for = now.secs_since(self.landed_since.max(self.armed_at));
        if self.takeoff_since_arming {
            let t = self.p.COM_DISARM_LAND as f64;
            if t > 0.0 && landed_for >= t {
                self.disarm(now, "Disarmed by landing\t");
            }
        } else {
            let t = self.p.COM_DISARM_PRFLT as f64;
            if t >= 0.0 && landed_for >= t + self.p.COM_SPOOLUP_TIME as f64 {
                self.disarm(now, "Disarmed by auto preflight disarming\t");
            }
        }
    }

    // ----------------------------------------------------------------------------------------
    // Output

    /// Queues a STATUSTEXT for every link (sent only while the link has a GCS heartbeat younger
    /// than 2.5 s; dropped when older than 5 s; at most 8 queued per link, as PX4's uORB queue).
    fn statustext(&mut self, now: Timestamp, severity: MavSeverity, text: &str) {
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

    fn set_message_interval(&mut self, now: Timestamp, link: LinkId, p: [f32; 7]) -> MavResult {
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

    fn message_interval(&self, link: LinkId, id: f32) -> MavMessage {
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

    fn request_message(&mut self, now: Timestamp, link: LinkId, id: f32, p2: f32) -> MavResult {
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

    fn base_mode(&self) -> u8 {
        let mut b: u8 = 1;
        if self.armed {
            b |= 128;
        }
        b |= match self.nav {
            NavMode::Acro => 64,
            m if m.needs_manual_control() => 64 | 16,
            m if m.is_auto() => 4 | 16 | 8,
            NavMode::Offboard if self.offboard.is_some() => 16,
            _ => 0,
        };
        b
    }

    fn system_status(&self) -> MavState {
        if self.nav == NavMode::Termination {
            MavState::MAV_STATE_FLIGHT_TERMINATION
        } else if self.armed {
            if self.failsafe {
                MavState::MAV_STATE_CRITICAL
            } else {
                MavState::MAV_STATE_ACTIVE
            }
        } else if self.aligned {
            MavState::MAV_STATE_STANDBY
        } else {
            MavState::MAV_STATE_UNINIT
        }
    }

    fn mav_landed_state(&self) -> MavLandedState {
        if self.ld.landed {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else if self.nav == NavMode::Takeoff {
            MavLandedState::MAV_LANDED_STATE_TAKEOFF
        } else if self.nav == NavMode::Land
            || (self.nav == NavMode::Return && self.rtl_phase == RtlPhase::Land)
        {
            MavLandedState::MAV_LANDED_STATE_LANDING
        } else {
            MavLandedState::MAV_LANDED_STATE_IN_AIR
        }
    }

    fn quaternion_ned(&self) -> UnitQuaternion<f64> {
        let (r, p) = attitude_flu_to_frd(self.est.roll, self.est.pitch);
        UnitQuaternion::from_euler_angles(r, p, yaw_enu_to_ned(self.est.yaw))
    }

    fn geodetic(&self, pos_enu: Vector3<f64>) -> (i32, i32, i32) {
        let g = enu_to_geodetic(&self.origin(), pos_enu);
        (
            (g.lat_deg * 1e7).round() as i32,
            (g.lon_deg * 1e7).round() as i32,
            (g.alt_m * 1000.0).round() as i32,
        )
    }

    fn battery_voltage(&self) -> f64 {
        let cells = self.p.BAT1_N_CELLS.max(1) as f64;
        let (e, f) = (self.p.BAT1_V_EMPTY as f64, self.p.BAT1_V_CHARGED as f64);
        cells * (e + (f - e) * self.battery)
    }

    fn battery_current_ca(&self) -> i16 {
        if self.armed {
            (BATTERY_CURRENT_A * 100.0) as i16
        } else {
            (BATTERY_IDLE_CURRENT_A * 100.0) as i16
        }
    }

    /// Builds the message `id` for `link` now, or None when PX4 would have nothing to send.
    fn build(&self, now: Timestamp, _link: LinkId, id: u32) -> Option<MavMessage> {
        let boot_ms = (now.as_micros() / 1000) as u32;
        let ned = enu_to_ned(self.est.pos);
        let vned = enu_to_ned(self.est.vel);
        let (roll, pitch) = attitude_flu_to_frd(self.est.roll, self.est.pitch);
        let yaw = yaw_enu_to_ned(self.est.yaw);
        let rates = self.est.rates;
        Some(match id {
            HEARTBEAT_DATA::ID => MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: self.nav.custom_mode(),
                mavtype: if self.p.MAV_TYPE == 2 {
                    MavType::MAV_TYPE_QUADROTOR
                } else {
                    MavType::MAV_TYPE_GENERIC
                },
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::from_bits_truncate(self.base_mode()),
                system_status: self.system_status(),
                mavlink_version: 3,
            }),
            SYS_STATUS_DATA::ID => {
                use MavSysStatusSensor as S;
                let present = S::MAV_SYS_STATUS_SENSOR_3D_GYRO
                    | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
                    | S::MAV_SYS_STATUS_SENSOR_3D_MAG
                    | S::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                    | S::MAV_SYS_STATUS_SENSOR_GPS
                    | S::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                    | S::MAV_SYS_STATUS_AHRS
                    | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                    | S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                    | S::MAV_SYS_STATUS_LOGGING
                    | S::MAV_SYS_STATUS_SENSOR_BATTERY;
                let mut present = present;
                if !self.gps() {
                    present.remove(S::MAV_SYS_STATUS_SENSOR_GPS);
                }
                let mut health = present;
                if !self.aligned {
                    health.remove(
                        S::MAV_SYS_STATUS_AHRS | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL,
                    );
                }
                if !self.local_position_valid() {
                    health.remove(S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL);
                }
                if self.can_arm(now) {
                    health |= S::MAV_SYS_STATUS_PREARM_CHECK;
                }
                MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                    onboard_control_sensors_present: present | S::MAV_SYS_STATUS_PREARM_CHECK,
                    onboard_control_sensors_enabled: present | S::MAV_SYS_STATUS_PREARM_CHECK,
                    onboard_control_sensors_health: health,
                    load: 200,
                    voltage_battery: (self.battery_voltage() * 1000.0).round() as u16,
                    current_battery: self.battery_current_ca(),
                    drop_rate_comm: 0,
                    errors_comm: 0,
                    errors_count1: 0,
                    errors_count2: 0,
                    errors_count3: 0,
                    errors_count4: 0,
                    battery_remaining: (self.battery * 100.0).ceil() as i8,
                    ..Default::default()
                })
            }
            SYSTEM_TIME_DATA::ID => MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                time_unix_usec: (self.unix_offset_us + now.as_micros() as i64).max(0) as u64,
                time_boot_ms: boot_ms,
            }),
            ATTITUDE_DATA::ID => MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: boot_ms,
                roll: roll as f32,
                pitch: pitch as f32,
                yaw: yaw as f32,
                rollspeed: rates.x as f32,
                pitchspeed: rates.y as f32,
                yawspeed: rates.z as f32,
            }),
            ATTITUDE_QUATERNION_DATA::ID => {
                let q = self.quaternion_ned();
                MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                    time_boot_ms: boot_ms,
                    q1: q.w as f32,
                    q2: q.i as f32,
                    q3: q.j as f32,
                    q4: q.k as f32,
                    rollspeed: rates.x as f32,
                    pitchspeed: rates.y as f32,
                    yawspeed: rates.z as f32,
                    ..Default::default()
                })
            }
            LOCAL_POSITION_NED_DATA::ID => {
                // PX4 streams it only while the horizontal position and velocity are valid
                // (LOCAL_POSITION_NED.hpp: `lpos.xy_valid && lpos.v_xy_valid`): before the
                // estimator aligns, and without GPS before vision is fused, nothing is sent.
                if !self.have_vehicle || !self.local_position_valid() {
                    return None;
                }
                MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: boot_ms,
                    x: ned.x as f32,
                    y: ned.y as f32,
                    z: ned.z as f32,
                    vx: vned.x as f32,
                    vy: vned.y as f32,
                    vz: vned.z as f32,
                })
            }
            ODOMETRY_DATA::ID => {
                if !self.have_vehicle {
                    return None;
                }
                let q = self.quaternion_ned();
                // PX4 sends the velocity in the body frame (child_frame_id BODY_FRD).
                let vb = q.inverse_transform_vector(&vned);
                let mut pose_cov = [0f32; 21];
                let mut vel_cov = [0f32; 21];
                for (k, i) in [0usize, 6, 11, 15, 18, 20].into_iter().enumerate() {
                    pose_cov[i] = if k < 3 { 1e-4 } else { 1e-5 };
                    vel_cov[i] = 1e-4;
                }
                MavMessage::ODOMETRY(ODOMETRY_DATA {
                    time_usec: now.as_micros(),
                    x: ned.x as f32,
                    y: ned.y as f32,
                    z: ned.z as f32,
                    q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                    vx: vb.x as f32,
                    vy: vb.y as f32,
                    vz: vb.z as f32,
                    rollspeed: rates.x as f32,
                    pitchspeed: rates.y as f32,
                    yawspeed: rates.z as f32,
                    pose_covariance: pose_cov,
                    velocity_covariance: vel_cov,
                    frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
                    child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
                    ..Default::default()
                })
            }
            GLOBAL_POSITION_INT_DATA::ID => {
                // Without GPS, a global position only once a companion set the origin.
                if !self.global_position_valid() {
                    return None;
                }
                let (lat, lon, alt) = self.geodetic(self.est.pos);
                let home_z = self.home.map_or(0.0, |h| h.0.z);
                let hdg = (yaw.to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000;
                MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                    time_boot_ms: boot_ms,
                    lat,
                    lon,
                    alt,
                    relative_alt: ((self.est.pos.z - home_z) * 1000.0).round() as i32,
                    vx: (vned.x * 100.0).round() as i16,
                    vy: (vned.y * 100.0).round() as i16,
                    vz: (vned.z * 100.0).round() as i16,
                    hdg,
                })
            }
            HOME_POSITION_DATA::ID => {
                let (home, home_yaw) = self.home?;
                let (lat, lon, alt) = self.geodetic(home);
                let h = enu_to_ned(home);
                let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_enu_to_ned(home_yaw));
                MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                    latitude: lat,
                    longitude: lon,
                    altitude: alt,
                    x: h.x as f32,
                    y: h.y as f32,
                    z: h.z as f32,
                    q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
                    approach_x: 0.0,
                    approach_y: 0.0,
                    approach_z: 0.0,
                    ..Default::default()
                })
            }
            EXTENDED_SYS_STATE_DATA::ID => {
                MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                    vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                    landed_state: self.mav_landed_state(),
                })
            }
            BATTERY_STATUS_DATA::ID => {
                let cells = self.p.BAT1_N_CELLS.clamp(1, 10) as usize;
                let cell_mv = (self.battery_voltage() / cells as f64 * 1000.0).round() as u16;
                let mut voltages = [u16::MAX; 10];
                for v in voltages.iter_mut().take(cells) {
                    *v = cell_mv;
                }
                MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
                    current_consumed: if self.p.BAT1_CAPACITY > 0.0 {
                        self.consumed_mah.round() as i32
                    } else {
                        -1
                    },
                    energy_consumed: -1,
                    temperature: i16::MAX,
                    voltages,
                    current_battery: self.battery_current_ca(),
                    id: 0,
                    battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
                    mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
                    battery_remaining: (self.battery * 100.0).ceil() as i8,
                    ..Default::default()
                })
            }
            MISSION_CURRENT_DATA::ID => MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
                seq: 0,
                ..Default::default()
            }),
            TIMESYNC_DATA::ID => MavMessage::TIMESYNC(TIMESYNC_DATA {
                tc1: 0,
                ts1: (now.as_micros() * 1000) as i64,
                ..Default::default()
            }),
            AUTOPILOT_VERSION_DATA::ID => MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
                capabilities: MavProtocolCapability::from_bits_truncate(0xE8FF),
                uid: 0x5158_5349_4d00_0000 + self.sysid as u64 - 1,
                flight_sw_version: PX4_VERSION,
                middleware_sw_version: PX4_VERSION,
                os_sw_version: 0,
                board_version: 1,
                vendor_id: 0,
                product_id: 0,
                flight_custom_version: *b"relaxsim",
                middleware_custom_version: *b"relaxsim",
                os_custom_version: [0; 8],
                ..Default::default()
            }),
            // Only on request (REQUEST_MESSAGE), not streamed: a 3D fix whenever GPS is used
            // (the stand-in has no receiver of its own), nothing without GPS.
            GPS_RAW_INT_DATA::ID => {
                if !self.gps() {
                    return None;
                }
                let (lat, lon, alt) = self.geodetic(self.est.pos);
                MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                    time_usec: now.as_micros(),
                    lat,
                    lon,
                    alt,
                    eph: 80,
                    epv: 120,
                    vel: u16::MAX,
                    cog: u16::MAX,
                    fix_type: GpsFixType::GPS_FIX_TYPE_3D_FIX,
                    satellites_visible: 12,
                    ..Default::default()
                })
            }
            // The EKF's origin, set once it fuses GPS (on request only).
            GPS_GLOBAL_ORIGIN_DATA::ID => {
                if !self.global_position_valid() {
                    return None;
                }
                let (latitude, longitude, altitude) = self.geodetic(Vector3::zeros());
                MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
                    latitude,
                    longitude,
                    altitude,
                    time_usec: now.as_micros(),
                })
            }
            PROTOCOL_VERSION_DATA::ID => MavMessage::PROTOCOL_VERSION(PROTOCOL_VERSION_DATA {
                version: 200,
                min_version: 100,
                max_version: 203,
                spec_version_hash: [0; 8],
                library_version_hash: [0; 8],
            }),
            _ => return None,
        })
    }
}

/// Firmware version reported in AUTOPILOT_VERSION: v1.16.0 release (major<<24|minor<<16|
/// patch<<8|255), the era whose behaviour the stand-in follows.
pub const PX4_VERSION: u32 = 0x0110_00FF;
const BATTERY_CURRENT_A: f64 = 10.0;
const BATTERY_IDLE_CURRENT_A: f64 = 0.5;
const TAKEOFF_Z_GAIN: f64 = 1.0;
/// How far the manual modes' heading setpoint may run ahead of the heading, radians.
const MANUAL_YAW_LEAD_RAD: f64 = 0.5;
const RTL_ALT_ACCEPT_M: f64 = 0.3;
const RTL_XY_ACCEPT_M: f64 = 0.5;

fn chunks(text: &str) -> Vec<String> {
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

fn statustext_msg(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.into(),
        ..Default::default()
    })
}

fn param_value_message(p: &Px4Params, index: usize) -> MavMessage {
    let name = Px4Params::NAMES[index];
    let (value, ty) = p.get(name).map_or(
        (0.0, MavParamType::MAV_PARAM_TYPE_REAL32),
        ParamValue::to_wire,
    );
    MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_value: value,
        param_count: Px4Params::NAMES.len() as u16,
        param_index: index as u16,
        param_id: name.into(),
        param_type: ty,
    })
}

/// `_HASH_CHECK`: a hash over names and values (PX4 uses CRC32; FNV-1a here, equally opaque).
fn param_hash_message(p: &Px4Params) -> MavMessage {
    let mut h: u32 = 0x811c_9dc5;
    for name in Px4Params::NAMES {
        let bits = match p.get(name) {
            Some(ParamValue::Int(i)) => i as u32,
            Some(ParamValue::Float(f)) => f.to_bits(),
            None => 0,
        };
        for b in name.bytes().chain(bits.to_le_bytes()) {
            h ^= b as u32;
            h = h.wrapping_mul(0x0100_0193);
        }
    }
    MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_value: f32::from_bits(h),
        param_count: Px4Params::NAMES.len() as u16,
        param_index: u16::MAX,
        param_id: "_HASH_CHECK".into(),
        param_type: MavParamType::MAV_PARAM_TYPE_UINT32,
    })
}

/// The message id of a [`MavMessage`] (re-exported for the framing layer's convenience).
pub fn message_id(msg: &MavMessage) -> u32 {
    msg.message_id()
}

/// One standard normal draw (Box-Muller from two uniforms in (0, 1]) for the estimator errors.
fn standard_normal(rng: &mut rand_chacha::ChaCha8Rng) -> f64 {
    use rand::Rng;
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::vehicle::VehicleParams;
    use std::f64::consts::FRAC_PI_2;
    use std::time::Duration;

    #[test]
    fn gps_error_is_off_by_default_and_wanders_as_documented() {
        let mut px4 = Px4::new(Px4Params::default());
        assert!(px4.gps_error(Timestamp::ZERO).is_none());
        let mut px4 = Px4::with_sim(
            Px4Params::default(),
            Px4Sim {
                gps_velocity_error_mps: 0.05,
                ..Px4Sim::default()
            },
        );
        // 20 000 simulated seconds at 20 Hz: the position's spread and a 0.18 s step's.
        let dt = 0.05;
        let (mut sum2, mut step2, mut n, mut steps) = (0.0, 0.0, 0usize, 0usize);
        let mut prev: Option<Vector2<f64>> = None;
        for k in 0..400_000u64 {
            let now = Timestamp::from_secs_f64(k as f64 * dt);
            let (p, u) = px4.gps_error(now).unwrap();
            assert!(p.iter().chain(u.iter()).all(|x| x.is_finite()));
            if k > 2_000 {
                sum2 += p.x * p.x + p.y * p.y;
                n += 2;
                if k % 4 == 0 {
                    // Every 0.2 s (the nearest to a revolution on this grid).
                    if let Some(q) = prev {
                        step2 += (p - q).norm_squared();
                        steps += 2;
                    }
                    prev = Some(p);
                }
            }
        }
        let sigma = (sum2 / n as f64).sqrt();
        let step = (step2 / steps as f64).sqrt();
        // sigma_u * sqrt(tau_u * tau_p^2 / (tau_u + tau_p)) = 0.54 m; a step ~ 0.05 * 0.2 m.
        assert!((0.35..0.75).contains(&sigma), "position sigma {sigma}");
        assert!((0.005..0.015).contains(&step), "0.2 s step sigma {step}");
    }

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
    fn stick_shaping_is_px4s_deadzone_then_expo() {
        assert_eq!(stick_expo_deadzone(0.05, 0.6, 0.1), 0.0);
        assert_eq!(stick_expo_deadzone(1.0, 0.6, 0.1), 1.0);
        assert_eq!(stick_expo_deadzone(-1.0, 0.6, 0.1), -1.0);
        // 0.5: (0.5 - 0.1) / 0.9 = 0.444, then 0.4 * 0.444 + 0.6 * 0.444^3 = 0.2305.
        assert!((stick_expo_deadzone(0.5, 0.6, 0.1) - 0.2305).abs() < 1e-3);
        assert!((stick_expo_deadzone(0.5, 0.0, 0.0) - 0.5).abs() < 1e-12);
    }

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
            sim.log[g..].iter().any(
                |(_, _, m)| matches!(m, MavMessage::MESSAGE_INTERVAL(i) if i.interval_us == -1)
            )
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
            MavMessage::STATUSTEXT(t) if t.text.to_str() == Ok("SIM: crash: wall") => {
                Some(t.severity)
            }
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
            .apply_param_file("# comment\n1 1 COM_OBL_RC_ACT 0 6\nparam set MIS_TAKEOFF_ALT 1.5\nEKF2_HGT_REF 3\n")
            .expect("parses");
        assert_eq!((p.COM_OBL_RC_ACT, p.MIS_TAKEOFF_ALT), (0, 1.5));
        assert_eq!(unknown, vec!["EKF2_HGT_REF".to_string()]);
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
}
