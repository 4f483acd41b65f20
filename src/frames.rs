//! Frame conventions, in one place.
//!
//! Internally relax uses REP-103: a local map frame ENU (x east, y north, z up, yaw
//! counter-clockwise from east) and a body frame FLU (x forward, y left, z up). PX4 speaks NED
//! (x north, y east, z down, yaw clockwise from north) and body FRD. The RPLiDAR reports
//! clockwise degrees in its own frame, which [`LidarMount`] places on the body. Every conversion
//! between those lives here, and only here.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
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

/// How the RPLiDAR sits on the vehicle: `[lidar.mount]` in the daemon's configuration, and in a
/// SITL scenario's `[lidar]` for the simulated one. The default is the identity: the A1 upright
/// at the vehicle's reference point, its 0° on the nose.
///
/// Top view (z up, body FLU), an A1 turned by `yaw_deg` = +90 and offset forward and left:
///
/// ```text
///                  body x (nose)
///                      ^
///                      |   A1 at (x_m, y_m)
///       A1's 0° <---[A1]      yaw_deg: where the A1's 0° points, counter-clockwise
///                      |      from the nose (REP-103), here +90: to the left
///                      |
///      body y <--------+ vehicle's reference point
/// ```
///
/// Upright, the A1's angles grow clockwise seen from above; `upside_down` (the A1 hung under
/// the frame, its top facing down) makes them grow counter-clockwise seen from above: the scan
/// is mirrored. `yaw_deg` is where the 0° mark points once mounted, whichever way up.
///
/// The A1's centre of rotation is taken in the body's horizontal plane through the reference
/// point: a height above or below it is not modelled (levelling then puts a return a few
/// centimetres too high or low, within `navigator.ground_tolerance_m`).
#[derive(Copy, Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LidarMount {
    /// Where the A1's 0° points, degrees counter-clockwise from the vehicle's nose seen from
    /// above (REP-103: 90 = to the left, -90 = to the right), within ±360.
    pub yaw_deg: f64,
    /// The A1 is mounted upside down (hanging under the frame): seen from above its angles grow
    /// counter-clockwise.
    pub upside_down: bool,
    /// The A1's centre, metres forward of the vehicle's reference point (body x), within ±1.
    pub x_m: f64,
    /// The A1's centre, metres left of the vehicle's reference point (body y), within ±1.
    pub y_m: f64,
}

/// Largest lidar offset from the vehicle's reference point [`LidarMount::problems`] accepts,
/// metres: the A1 sits on the airframe.
pub const MAX_LIDAR_OFFSET_M: f64 = 1.0;

impl LidarMount {
    /// Upright, at the reference point, 0° on the nose: the scan needs no conversion beyond
    /// [`lidar_cw_deg_to_ccw_rad`].
    pub fn is_identity(&self) -> bool {
        *self == LidarMount::default()
    }

    /// Problems with the values, each naming its key under `key` (e.g. `lidar.mount`).
    pub fn problems(&self, key: &str) -> Vec<String> {
        self.violations()
            .into_iter()
            .map(|(field, why)| format!("{key}.{field} {why}"))
            .collect()
    }

    /// The fields out of range and why: `(field, "must be ...")`.
    pub fn violations(&self) -> Vec<(&'static str, String)> {
        let mut p = Vec::new();
        if !(-360.0..=360.0).contains(&self.yaw_deg) {
            p.push((
                "yaw_deg",
                format!(
                    "must be a number within -360..=360 degrees, got {}",
                    self.yaw_deg
                ),
            ));
        }
        for (name, v) in [("x_m", self.x_m), ("y_m", self.y_m)] {
            if !(-MAX_LIDAR_OFFSET_M..=MAX_LIDAR_OFFSET_M).contains(&v) {
                p.push((
                    name,
                    format!(
                        "must be a number within -{MAX_LIDAR_OFFSET_M}..={MAX_LIDAR_OFFSET_M} m, got {v}"
                    ),
                ));
            }
        }
        p
    }

    /// Body-frame bearing (counter-clockwise radians from the nose, `[0, 2π)`) of the A1's beam
    /// at its clockwise angle `angle_cw_deg`, as seen from the A1's centre.
    pub fn beam_bearing(&self, angle_cw_deg: f64) -> f64 {
        if self.upside_down {
            wrap_two_pi((angle_cw_deg + self.yaw_deg).to_radians())
        } else {
            // `a - 0.0` is `a`: the identity mount gives today's bearings bit for bit.
            lidar_cw_deg_to_ccw_rad(angle_cw_deg - self.yaw_deg)
        }
    }

    /// [`LidarMount::beam_bearing`] of a beam given in the A1's own frame as counter-clockwise
    /// radians (its clockwise angle mirrored, as [`lidar_cw_deg_to_ccw_rad`] gives it): what the
    /// simulated sensor casts.
    pub fn beam_bearing_of_sensor_ccw(&self, angle_ccw_rad: f64) -> f64 {
        let yaw = self.yaw_deg.to_radians();
        if self.upside_down {
            wrap_two_pi(yaw - angle_ccw_rad)
        } else {
            wrap_two_pi(yaw + angle_ccw_rad)
        }
    }

    /// The A1's centre in the body frame (FLU x, y), metres.
    pub fn offset_m(&self) -> [f64; 2] {
        [self.x_m, self.y_m]
    }

    /// One A1 reading (its clockwise angle in degrees and its range in metres, 0 = no return)
    /// as the body frame sees it: the bearing (counter-clockwise radians from the nose,
    /// `[0, 2π)`) and range of the return from the vehicle's reference point. An offset mount
    /// changes both; a reading without a return keeps range 0 (at the beam's bearing).
    pub fn reading_to_body(&self, angle_cw_deg: f64, range_m: f64) -> (f64, f64) {
        let bearing = self.beam_bearing(angle_cw_deg);
        let returned = range_m > 0.0 && range_m < f64::INFINITY;
        if (self.x_m == 0.0 && self.y_m == 0.0) || !returned {
            return (bearing, range_m);
        }
        let (s, c) = bearing.sin_cos();
        let (x, y) = (self.x_m + range_m * c, self.y_m + range_m * s);
        (wrap_two_pi(y.atan2(x)), x.hypot(y))
    }
}

/// A point on Earth: WGS-84 latitude and longitude, degrees, and altitude, metres AMSL.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    /// Latitude, degrees north.
    pub lat_deg: f64,
    /// Longitude, degrees east.
    pub lon_deg: f64,
    /// Altitude, metres above mean sea level.
    pub alt_m: f64,
}

/// PX4's radius of the Earth for its local projection (`CONSTANTS_RADIUS_OF_EARTH`), metres.
pub const EARTH_RADIUS_M: f64 = 6_371_000.0;

/// `p` in the local ENU frame of `origin`, metres, with PX4's own projection (its
/// `MapProjection`: azimuthal equidistant about the origin), so that a local position here is
/// the one PX4's EKF reports for the same point.
pub fn geodetic_to_enu(origin: &Geodetic, p: &Geodetic) -> Vector3<f64> {
    let (lat0, lon0) = (origin.lat_deg.to_radians(), origin.lon_deg.to_radians());
    let (lat, lon) = (p.lat_deg.to_radians(), p.lon_deg.to_radians());
    let (sin0, cos0) = lat0.sin_cos();
    let (sin_lat, cos_lat) = lat.sin_cos();
    let cos_d_lon = (lon - lon0).cos();
    let c = (sin0 * sin_lat + cos0 * cos_lat * cos_d_lon)
        .clamp(-1.0, 1.0)
        .acos();
    let k = if c.abs() > 0.0 { c / c.sin() } else { 1.0 };
    let north = k * (cos0 * sin_lat - sin0 * cos_lat * cos_d_lon) * EARTH_RADIUS_M;
    let east = k * cos_lat * (lon - lon0).sin() * EARTH_RADIUS_M;
    Vector3::new(east, north, p.alt_m - origin.alt_m)
}

/// Inverse of [`geodetic_to_enu`]: the point `enu` metres from `origin`.
pub fn enu_to_geodetic(origin: &Geodetic, enu: Vector3<f64>) -> Geodetic {
    let (lat0, lon0) = (origin.lat_deg.to_radians(), origin.lon_deg.to_radians());
    let (sin0, cos0) = lat0.sin_cos();
    let (x, y) = (enu.y / EARTH_RADIUS_M, enu.x / EARTH_RADIUS_M);
    let c = x.hypot(y);
    let (lat, lon) = if c > 0.0 {
        let (sin_c, cos_c) = c.sin_cos();
        (
            (cos_c * sin0 + x * sin_c * cos0 / c).asin(),
            lon0 + (y * sin_c).atan2(c * cos0 * cos_c - x * sin0 * sin_c),
        )
    } else {
        (lat0, lon0)
    };
    Geodetic {
        lat_deg: lat.to_degrees(),
        lon_deg: lon.to_degrees(),
        alt_m: origin.alt_m + enu.z,
    }
}

/// An attitude quaternion of the FRD body in NED (PX4's, `[w, x, y, z]`) as our FLU roll,
/// pitch and ENU yaw.
pub fn attitude_from_ned_quaternion(q: [f64; 4]) -> (f64, f64, f64) {
    let uq = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[0], q[1], q[2], q[3],
    ));
    let (roll, pitch, yaw) = uq.euler_angles();
    let (r, p) = attitude_frd_to_flu(roll, pitch);
    (r, p, yaw_ned_to_enu(yaw))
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
    fn px4_projection_round_trips_and_has_the_right_scale() {
        let home = Geodetic {
            lat_deg: 47.397742,
            lon_deg: 8.545594,
            alt_m: 489.4,
        };
        // 1e-5 degree of latitude is 1.112 m on PX4's sphere; of longitude, that times cos(lat).
        let north = geodetic_to_enu(
            &home,
            &Geodetic {
                lat_deg: home.lat_deg + 1e-5,
                ..home
            },
        );
        assert!(
            (north.y - 1.11195).abs() < 1e-4 && north.x.abs() < 1e-9,
            "{north}"
        );
        let east = geodetic_to_enu(
            &home,
            &Geodetic {
                lon_deg: home.lon_deg + 1e-5,
                ..home
            },
        );
        let want = 1.11195 * home.lat_deg.to_radians().cos();
        assert!((east.x - want).abs() < 1e-4, "{east} vs {want}");
        for enu in [
            Vector3::new(35.0, -20.0, 3.0),
            Vector3::new(-400.0, 1200.0, -2.0),
        ] {
            let back = geodetic_to_enu(&home, &enu_to_geodetic(&home, enu));
            assert!((back - enu).norm() < 1e-6, "{back} vs {enu}");
        }
    }

    #[test]
    fn ned_quaternion_attitude_in_our_frames() {
        // Facing east (NED yaw 90 degrees), level: ENU yaw 0.
        let h = std::f64::consts::FRAC_PI_4;
        let (r, p, y) = attitude_from_ned_quaternion([h.cos(), 0.0, 0.0, h.sin()]);
        assert!(
            close(r, 0.0) && close(p, 0.0) && close(y, 0.0),
            "{r} {p} {y}"
        );
        // Nose up 0.1 rad facing north (FRD pitch +0.1): FLU pitch -0.1, ENU yaw 90 degrees.
        let (r, p, y) = attitude_from_ned_quaternion([0.05f64.cos(), 0.0, 0.05f64.sin(), 0.0]);
        assert!(
            close(r, 0.0) && close(p, -0.1) && close(y, FRAC_PI_2),
            "{r} {p} {y}"
        );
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

    /// The body-frame point of a reading.
    fn point(m: &LidarMount, cw_deg: f64, r: f64) -> (f64, f64) {
        let (b, range) = m.reading_to_body(cw_deg, r);
        (range * b.cos(), range * b.sin())
    }

    fn close_pt(a: (f64, f64), b: (f64, f64)) -> bool {
        close(a.0, b.0) && close(a.1, b.1)
    }

    #[test]
    fn identity_mount_is_todays_conversion_bit_for_bit() {
        let m = LidarMount::default();
        assert!(m.is_identity());
        for k in 0..23040u32 {
            // Every angle a standard node can carry (1/64 degree), and its range unchanged.
            let a = k as f64 / 64.0;
            let r = (k % 700) as f32 / 50.0;
            let (b, range) = m.reading_to_body(a, r as f64);
            assert_eq!(b.to_bits(), lidar_cw_deg_to_ccw_rad(a).to_bits(), "{a}");
            assert_eq!((range as f32).to_bits(), r.to_bits());
        }
    }

    #[test]
    fn mount_yaw_turns_the_a1s_zero_counter_clockwise() {
        // GIVEN the A1's 0° pointing left (yaw +90)
        let m = LidarMount {
            yaw_deg: 90.0,
            ..Default::default()
        };
        // THEN its 0° is the body's +y, its 90° (clockwise: its right) the nose
        assert!(close(m.beam_bearing(0.0), FRAC_PI_2));
        assert!(close_pt(point(&m, 0.0, 2.0), (0.0, 2.0)));
        assert!(close_pt(point(&m, 90.0, 2.0), (2.0, 0.0)));
        assert!(close_pt(point(&m, 180.0, 2.0), (0.0, -2.0)));
        // AND a turn to the right is the same as -90 or +270
        let right = LidarMount {
            yaw_deg: -90.0,
            ..Default::default()
        };
        let right2 = LidarMount {
            yaw_deg: 270.0,
            ..Default::default()
        };
        for a in [0.0, 33.0, 271.5] {
            assert!(close(
                wrap_pi(right.beam_bearing(a) - right2.beam_bearing(a)),
                0.0
            ));
            assert!(close(
                wrap_pi(right.beam_bearing(a) - lidar_cw_deg_to_ccw_rad(a) + FRAC_PI_2),
                0.0
            ));
        }
    }

    #[test]
    fn upside_down_mount_mirrors_the_scan() {
        // GIVEN the A1 hung under the frame, 0° on the nose
        let m = LidarMount {
            upside_down: true,
            ..Default::default()
        };
        // THEN its clockwise angles are counter-clockwise bearings: its 90° is the body's left
        assert!(close(m.beam_bearing(0.0), 0.0));
        assert!(close_pt(point(&m, 90.0, 3.0), (0.0, 3.0)));
        assert!(close_pt(point(&m, 270.0, 3.0), (0.0, -3.0)));
        assert!(close(m.beam_bearing(30.0), 30f64.to_radians()));
        // AND upright the same reading is on the right
        assert!(close_pt(
            point(&LidarMount::default(), 90.0, 3.0),
            (0.0, -3.0)
        ));
        // AND with a yaw the mirror is about the A1's own 0° axis
        let m = LidarMount {
            upside_down: true,
            yaw_deg: 135.0,
            ..Default::default()
        };
        assert!(close(m.beam_bearing(0.0), 135f64.to_radians()));
        assert!(close(m.beam_bearing(10.0), 145f64.to_radians()));
    }

    #[test]
    fn offset_mount_moves_range_and_bearing_to_the_vehicles_centre() {
        // GIVEN the A1 0.1 m forward and 0.05 m left of the centre
        let m = LidarMount {
            x_m: 0.1,
            y_m: 0.05,
            ..Default::default()
        };
        // THEN a return 2 m ahead of the A1 is 2.1 m ahead of the centre, 0.05 m left
        assert!(close_pt(point(&m, 0.0, 2.0), (2.1, 0.05)));
        let (b, r) = m.reading_to_body(0.0, 2.0);
        assert!(close(r, 2.1f64.hypot(0.05)));
        assert!(close(b, 0.05f64.atan2(2.1)));
        // AND one 1 m to the A1's right (clockwise 90°) is at (0.1, -0.95)
        assert!(close_pt(point(&m, 90.0, 1.0), (0.1, -0.95)));
        // AND one 0.08 m behind the A1 is in front of the centre, bearing and all
        let (b, r) = m.reading_to_body(180.0, 0.08);
        assert!(close(r, 0.02f64.hypot(0.05)) && b < FRAC_PI_2, "{b} {r}");
        // AND no return stays no return, at the beam's bearing
        let (b, r) = m.reading_to_body(90.0, 0.0);
        assert!(close(b, 1.5 * PI) && r == 0.0);
        assert!(m.reading_to_body(90.0, f64::INFINITY).1.is_infinite());
    }

    #[test]
    fn a_full_mount_places_a_point_where_the_sensor_saw_it() {
        // GIVEN a rotated, mirrored and offset A1, and a point in the body frame
        let m = LidarMount {
            yaw_deg: 135.0,
            upside_down: true,
            x_m: 0.1,
            y_m: 0.05,
        };
        for &(px, py) in &[(3.0, 1.0), (-2.0, 0.5), (0.4, -4.0), (-1.0, -1.0)] {
            // WHEN the simulated sensor looks at it: the point in the A1's own frame (its
            // counter-clockwise angle as the model takes it, and the range)...
            let (dx, dy) = (px - m.x_m, py - m.y_m);
            let body_beam = dy.atan2(dx);
            let range = dx.hypot(dy);
            let sensor_ccw = wrap_two_pi(-(body_beam - m.yaw_deg.to_radians()));
            assert!(close(
                wrap_pi(m.beam_bearing_of_sensor_ccw(sensor_ccw) - body_beam),
                0.0
            ));
            // ...and its clockwise degrees on the wire
            let cw = ccw_rad_to_lidar_cw_deg(sensor_ccw);
            // THEN the daemon's conversion gives the point back
            assert!(close_pt(point(&m, cw, range), (px, py)), "{px} {py}");
        }
    }

    #[test]
    fn mount_problems_name_the_keys() {
        assert!(LidarMount::default().problems("lidar.mount").is_empty());
        let good = LidarMount {
            yaw_deg: -360.0,
            upside_down: true,
            x_m: 1.0,
            y_m: -1.0,
        };
        assert!(good.problems("lidar.mount").is_empty());
        for (bad, key) in [
            (
                LidarMount {
                    yaw_deg: 361.0,
                    ..Default::default()
                },
                "lidar.mount.yaw_deg",
            ),
            (
                LidarMount {
                    yaw_deg: f64::NAN,
                    ..Default::default()
                },
                "lidar.mount.yaw_deg",
            ),
            (
                LidarMount {
                    x_m: 1.5,
                    ..Default::default()
                },
                "lidar.mount.x_m",
            ),
            (
                LidarMount {
                    x_m: f64::NAN,
                    ..Default::default()
                },
                "lidar.mount.x_m",
            ),
            (
                LidarMount {
                    y_m: f64::NEG_INFINITY,
                    ..Default::default()
                },
                "lidar.mount.y_m",
            ),
        ] {
            let p = bad.problems("lidar.mount");
            assert_eq!(p.len(), 1, "{p:?}");
            assert!(p[0].starts_with(key), "{p:?}");
        }
    }

    #[test]
    fn wraps() {
        assert!(close(wrap_pi(3.0 * PI), PI));
        assert!(close(wrap_pi(-PI / 2.0 - TAU), -PI / 2.0));
        assert!(close(wrap_two_pi(-0.5), TAU - 0.5));
    }
}
