//! Frame conventions, in one place.
//!
//! Internally relax uses REP-103: a local map frame ENU (x east, y north, z up, yaw
//! counter-clockwise from east) and a body frame FLU (x forward, y left, z up). PX4 speaks NED
//! (x north, y east, z down, yaw clockwise from north) and body FRD. The RPLiDAR reports
//! clockwise degrees. Every conversion between those lives here, and only here.

use nalgebra::Vector3;
use std::f64::consts::{FRAC_PI_2, PI, TAU};

/// Wraps an angle to `(-π, π]`.
pub fn wrap_pi(a: f64) -> f64 {
    let mut r = a.rem_euclid(TAU);
    if r > PI {
        r -= TAU;
    }
    r
}

/// Wraps an angle to `[0, 2π)`.
pub fn wrap_two_pi(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    if r >= TAU { 0.0 } else { r }
}

/// A NED vector (PX4 local frame) into ENU.
pub fn ned_to_enu(v: Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.y, v.x, -v.z)
}

/// An ENU vector into NED (PX4 local frame).
pub fn enu_to_ned(v: Vector3<f64>) -> Vector3<f64> {
    Vector3::new(v.y, v.x, -v.z)
}

/// PX4 yaw (clockwise from north) into ours (counter-clockwise from east).
pub fn yaw_ned_to_enu(yaw_ned: f64) -> f64 {
    wrap_pi(FRAC_PI_2 - yaw_ned)
}

/// Our yaw (counter-clockwise from east) into PX4's (clockwise from north).
pub fn yaw_enu_to_ned(yaw_enu: f64) -> f64 {
    wrap_pi(FRAC_PI_2 - yaw_enu)
}

/// Roll and pitch of the FRD body in NED into roll and pitch of the FLU body in ENU.
///
/// Rolling right wing down is positive in FRD and, since FLU's x axis is the same, positive in FLU
/// too. Pitching nose up is positive in FRD; about FLU's y axis (pointing left) nose up is a
/// negative rotation.
pub fn attitude_frd_to_flu(roll_frd: f64, pitch_frd: f64) -> (f64, f64) {
    (roll_frd, -pitch_frd)
}

/// Inverse of [`attitude_frd_to_flu`].
pub fn attitude_flu_to_frd(roll_flu: f64, pitch_flu: f64) -> (f64, f64) {
    (roll_flu, -pitch_flu)
}

/// A RPLiDAR bearing (clockwise degrees from the sensor's forward axis) into ours
/// (counter-clockwise radians, `[0, 2π)`).
pub fn lidar_cw_deg_to_ccw_rad(angle_cw_deg: f64) -> f64 {
    wrap_two_pi(-angle_cw_deg.to_radians())
}

/// Our bearing (counter-clockwise radians) into the RPLiDAR's (clockwise degrees, `[0, 360)`).
pub fn ccw_rad_to_lidar_cw_deg(angle_ccw_rad: f64) -> f64 {
    let d = (-angle_ccw_rad.to_degrees()).rem_euclid(360.0);
    if d >= 360.0 { 0.0 } else { d }
}

/// A body-frame FLU vector rotated into the map frame by a heading.
pub fn body_to_map_2d(yaw: f64, x_body: f64, y_body: f64) -> (f64, f64) {
    let (s, c) = yaw.sin_cos();
    (c * x_body - s * y_body, s * x_body + c * y_body)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn ned_enu_round_trip_and_axes() {
        let north_1m_up_2m = Vector3::new(1.0, 0.0, -2.0); // NED
        let enu = ned_to_enu(north_1m_up_2m);
        assert_eq!(enu, Vector3::new(0.0, 1.0, 2.0));
        assert_eq!(enu_to_ned(enu), north_1m_up_2m);
    }

    #[test]
    fn yaw_conventions() {
        // Facing north: 0 in NED, +90° in ENU. Facing east: 90° NED, 0 ENU.
        assert!(close(yaw_ned_to_enu(0.0), FRAC_PI_2));
        assert!(close(yaw_ned_to_enu(FRAC_PI_2), 0.0));
        for k in -8..8 {
            let y = k as f64 * 0.4;
            assert!(close(wrap_pi(yaw_enu_to_ned(yaw_ned_to_enu(y)) - y), 0.0));
        }
    }

    #[test]
    fn lidar_angles_are_mirrored() {
        // 90° clockwise is the sensor's right, which is -90° = 270° counter-clockwise.
        assert!(close(lidar_cw_deg_to_ccw_rad(90.0), 1.5 * PI));
        assert!(close(lidar_cw_deg_to_ccw_rad(0.0), 0.0));
        assert!(close(
            ccw_rad_to_lidar_cw_deg(lidar_cw_deg_to_ccw_rad(33.0)),
            33.0
        ));
    }

    #[test]
    fn wraps() {
        assert!(close(wrap_pi(3.0 * PI), PI));
        assert!(close(wrap_pi(-PI / 2.0 - TAU), -PI / 2.0));
        assert!(close(wrap_two_pi(-0.5), TAU - 0.5));
    }
}
