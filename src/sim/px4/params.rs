//! The configuration: PX4's parameters (under their PX4 names, from a parameter file or the
//! PARAM protocol) and the stand-in's own settings.

use super::Px4;
use super::link::LinkId;
use crate::autopilot::params::ParamValue;
use crate::sim::estimator::DeadReckoning;
use mavlink::dialects::common::*;
use serde::{Deserialize, Serialize};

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
    /// ODOMETRY's time on PX4's clock ([`crate::sim::timesync`]) to get the time of the pose.
    EKF2_EV_DELAY: f32 = 0.0;
    /// EKF2's height reference: 0 barometer, 1 GPS (v1.16's default), 2 range finder, 3
    /// vision. Read by relaxd's parameter check; the stand-in's height does not depend on it
    /// (in the real firmware GPS with GPS off holds a stale height: relaxd refuses that).
    EKF2_HGT_REF: i32 = 1;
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
    /// The heading wander starts at takeoff, from zero: on the ground the estimate keeps the
    /// true heading, as the real PX4 v1.16 (SIH) did (within 0.1 degree), and the error grows
    /// in flight. Default `false`: the wander runs from boot, in its stationary state.
    pub yaw_error_in_flight_only: bool,
    /// The wander low-passed with this time constant, seconds, >= 0: PX4's heading error
    /// moved smoothly in the SIH flights (0.2-0.4 degree per lidar revolution, correlated
    /// over 5-10 s), where the Gauss-Markov process alone steps by `sigma · √(2·dt/tau)`.
    /// Default 0: not filtered.
    pub yaw_error_smooth_s: f64,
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
            yaw_error_in_flight_only: false,
            yaw_error_smooth_s: 0.0,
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

impl Px4 {
    /// PARAM_REQUEST_LIST for us: the hash, then every parameter, on the asking link.
    pub(super) fn param_request_list(&mut self, link: LinkId, r: &PARAM_REQUEST_LIST_DATA) {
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

    /// PARAM_REQUEST_READ for us: one parameter by index or by name (or the hash), on the
    /// asking link.
    pub(super) fn param_request_read(&mut self, link: LinkId, r: &PARAM_REQUEST_READ_DATA) {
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

    /// PARAM_SET for us: a known name with a value of its type is set, and the new value is
    /// sent on every link.
    pub(super) fn param_set(&mut self, s: &PARAM_SET_DATA) {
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
