//! The messages PX4 sends, streamed or on request, built from the state as it is now.

use super::failsafe::RtlPhase;
use super::link::LinkId;
use super::{BATTERY_CURRENT_A, BATTERY_IDLE_CURRENT_A, NavMode, PX4_VERSION, Px4};
use crate::frames::{attitude_flu_to_frd, enu_to_geodetic, enu_to_ned, yaw_enu_to_ned};
use crate::time::Timestamp;
use mavlink::MessageData;
use mavlink::dialects::common::*;
use nalgebra::{UnitQuaternion, Vector3};

impl Px4 {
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

    pub(super) fn mav_landed_state(&self) -> MavLandedState {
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
    pub(super) fn build(&self, now: Timestamp, _link: LinkId, id: u32) -> Option<MavMessage> {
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
