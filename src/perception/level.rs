//! Levelling and deskewing one revolution: from sensor-frame returns to horizontal returns.
//!
//! A 2D lidar on a multicopter scans in the body's plane, which tilts with roll and pitch (a
//! multicopter pitches to accelerate). A return at range `r` along a tilted beam is an obstacle at
//! horizontal distance `r·cos(elevation)`, and a beam that points down far enough hits the ground:
//! that return is not an obstacle at all. This module rotates each beam by the attitude, keeps its
//! horizontal bearing and horizontal range, and drops the ground hits.
//!
//! # Frames
//! - Input bearings and ranges are in the body frame (FLU), counter-clockwise from the vehicle's
//!   forward axis, from the vehicle's reference point: the scan assembler has already applied
//!   the lidar's mounting (`[lidar.mount]`: yaw, upside down, offset; see
//!   [`crate::frames::LidarMount::reading_to_body`]), so nothing here knows where the lidar sits.
//!   *(ours)* The lidar is mounted level, its scan plane the body's x-y plane through the
//!   reference point. A return is then the body point `range · (cos θ, sin θ, 0)` whatever the
//!   lidar's offset in that plane, and tilting that point by roll and pitch is exact: the
//!   offset needs no term of its own. A lidar above or below the reference point is not
//!   modelled; it moves a return's height by at most that height (covered by
//!   `ground_tolerance_m`) and its horizontal position by that height times `sin(tilt)`.
//! - Output bearings are in the **heading frame**: gravity-aligned, x = the vehicle's forward axis
//!   projected onto the horizontal plane, counter-clockwise, `[0, 2π)`. Adding the vehicle's yaw
//!   gives a map-frame bearing ([`super::sectors::min_pool`] does that).
//! - Attitude: FLU, `R = Rz(yaw)·Ry(pitch)·Rx(roll)`; positive roll = right side down, positive
//!   pitch = nose down (see [`crate::msg::VehicleState`] and [`crate::frames`]).
//!
//! # Deskew
//! The A1 turns at about 5-10 Hz, so a revolution lasts 100-200 ms and a yawing vehicle turns
//! during it. A sample taken `t` after the reference time, with sensor bearing `θ`, has heading-frame
//! bearing `θ + ω·t` relative to the heading *at the reference time* (`ω` = yaw rate, CCW). The
//! reference is [`ScanMotion::reference_offset_us`]; with the reference at the scan's start this
//! is exactly "each sample's `offset_us · yaw_rate` added to its bearing". The navigator puts the
//! reference at the time of the attitude it pairs with the scan, so the yaw it adds afterwards is
//! the yaw at that same instant. Roll and pitch are taken as constant over the revolution.

use crate::msg::{Scan, ScanSample, VehicleState};
use serde::{Deserialize, Serialize};
use std::f32::consts::TAU;

use super::PerceptionError;

/// How levelling treats the ground.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LevelOptions {
    /// Drop returns that are the ground seen by a tilted scan plane. Default `true`.
    pub ground_reject: bool,
    /// Only beams pointing down by more than this can be ground hits, degrees, `[0, 90)`.
    /// Default 2.0 (below that the beam meets the ground beyond 30 m from 1 m up, out of range).
    pub ground_min_depression_deg: f64,
    /// A downward beam whose end point is within this height of the ground (or below it) is a
    /// ground hit, metres, `>= 0`. Default 0.3: covers grass, EKF altitude error, the sensor's
    /// mounting height above the vehicle's reference point.
    pub ground_tolerance_m: f64,
}

impl Default for LevelOptions {
    fn default() -> Self {
        LevelOptions {
            ground_reject: true,
            ground_min_depression_deg: 2.0,
            ground_tolerance_m: 0.3,
        }
    }
}

impl LevelOptions {
    /// Checks every field against its documented range; the first problem found.
    pub fn validate(&self) -> Result<(), PerceptionError> {
        match self.violations().into_iter().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Every field out of its documented range.
    pub fn violations(&self) -> Vec<PerceptionError> {
        let mut out = Vec::new();
        let d = self.ground_min_depression_deg;
        if !(0.0..90.0).contains(&d) {
            out.push(PerceptionError::OutOfRange {
                field: "ground_min_depression_deg",
                value: d,
                why: "must be in [0, 90)",
            });
        }
        let t = self.ground_tolerance_m;
        if !(t >= 0.0 && t.is_finite()) {
            out.push(PerceptionError::OutOfRange {
                field: "ground_tolerance_m",
                value: t,
                why: "must be finite and >= 0",
            });
        }
        out
    }
}

/// The vehicle's motion during one revolution, as levelling needs it.
#[derive(Copy, Clone, Debug, Default, PartialEq)]
pub struct ScanMotion {
    /// Roll, FLU, radians (positive: right side down).
    pub roll: f64,
    /// Pitch, FLU, radians (positive: nose down).
    pub pitch: f64,
    /// Yaw rate, rad/s counter-clockwise.
    pub yaw_rate: f64,
    /// The instant bearings are deskewed to, µs after the scan's stamp (may be negative or beyond
    /// the last sample).
    pub reference_offset_us: i64,
    /// Height of the lidar above the ground, metres; `None` disables ground rejection.
    pub height_agl_m: Option<f64>,
}

impl ScanMotion {
    /// The motion from the newest vehicle state: attitude and yaw rate as they are, the deskew
    /// reference at the time of the attitude (`attitude_at`, else `stamp`) so that adding
    /// `state.yaw` to a levelled bearing gives its map bearing.
    ///
    /// *(ours)* The height above ground is `state.position.z`: the local ENU origin is where the
    /// EKF started, on the ground at take-off, and the terrain is taken as flat.
    pub fn from_state(scan: &Scan, state: &VehicleState) -> Self {
        let at = state.attitude_at.unwrap_or(state.stamp);
        ScanMotion {
            roll: state.roll,
            pitch: state.pitch,
            yaw_rate: state.yaw_rate,
            reference_offset_us: at.0 as i64 - scan.stamp.0 as i64,
            height_agl_m: Some(state.position.z),
        }
    }
}

/// A scan levelled with the vehicle's attitude and deskewed with its yaw rate, as horizontal
/// points in the heading frame (x forward, y left, metres): what the mapper and the localizer
/// match. `buf` is scratch space reused between calls.
fn horizontal_points(
    scan: &Scan,
    state: &VehicleState,
    opts: &LevelOptions,
    buf: &mut Vec<LevelSample>,
    out: &mut Vec<nalgebra::Vector2<f64>>,
) {
    level_into(
        &scan.samples,
        &ScanMotion::from_state(scan, state),
        opts,
        buf,
    );
    out.clear();
    out.extend(buf.iter().map(|s| {
        let (sn, cs) = (s.bearing_rad as f64).sin_cos();
        nalgebra::Vector2::new(s.range_m as f64 * cs, s.range_m as f64 * sn)
    }));
}

/// Moves every return of `scan` to where it would have been seen from the vehicle's position
/// at `ref_us` after the scan's stamp, with the vehicle's horizontal velocity in `v`: a sample
/// taken `dt` later than the reference is shifted by the body-frame displacement `v dt`.
/// Dropouts stay dropouts.
fn deskew_translation(scan: &Scan, v: &VehicleState, ref_us: u64, out: &mut Scan) {
    let (s, c) = v.yaw.sin_cos();
    // World velocity into the heading frame (x forward, y left).
    let (vx, vy) = (
        c * v.velocity.x + s * v.velocity.y,
        -s * v.velocity.x + c * v.velocity.y,
    );
    out.stamp = scan.stamp;
    out.samples.clear();
    out.samples.extend(scan.samples.iter().map(|smp| {
        if !smp.is_valid() {
            return *smp;
        }
        let dt = (smp.offset_us as f64 - ref_us as f64) * 1e-6;
        let a = smp.angle_rad as f64;
        let r = smp.range_m as f64;
        let (x, y) = (r * a.cos() + vx * dt, r * a.sin() + vy * dt);
        let mut moved = *smp;
        moved.angle_rad = y.atan2(x).rem_euclid(std::f64::consts::TAU) as f32;
        if moved.angle_rad >= std::f32::consts::TAU {
            moved.angle_rad = 0.0;
        }
        moved.range_m = (x * x + y * y).sqrt() as f32;
        moved
    }));
}

/// The middle of a revolution: halfway between its first and last samples (its stamp if it
/// has none). [`MatchInput::prepare`] returns the autopilot's pose at this instant.
pub fn scan_middle(scan: &Scan) -> crate::time::Timestamp {
    let mid_us = match (scan.samples.first(), scan.samples.last()) {
        (Some(a), Some(b)) => (a.offset_us as u64 + b.offset_us as u64) / 2,
        _ => 0,
    };
    crate::time::Timestamp::from_micros(scan.stamp.as_micros() + mid_us)
}

/// A revolution as the scan matchers (the mapper, the localizer) take it: levelled, deskewed
/// for the yaw rate and, if asked, for the vehicle's translation, as horizontal points in the
/// heading frame seen from where the vehicle was at the middle of the revolution. At 2 m/s a
/// 5.5 Hz revolution smears over 0.36 m without the translation deskew. Holds its scratch
/// buffers between scans.
#[derive(Clone, Debug, Default)]
pub struct MatchInput {
    deskewed: Scan,
    buf: Vec<LevelSample>,
    points: Vec<nalgebra::Vector2<f64>>,
}

impl MatchInput {
    /// Prepares `scan` with the vehicle state `v`; returns the autopilot's pose at the middle of
    /// the revolution (its position moved on by its velocity, its yaw as the levelling took
    /// it), in the autopilot's local frame: the pose the points are seen from.
    pub fn prepare(
        &mut self,
        scan: &Scan,
        v: &VehicleState,
        opts: &LevelOptions,
        translation: bool,
    ) -> crate::msg::Pose2 {
        let t_mid = scan_middle(scan).as_micros();
        let mid_us = t_mid - scan.stamp.as_micros();
        let pos_at = v.position_at.unwrap_or(v.stamp).as_micros();
        let dt_pos = (t_mid as f64 - pos_at as f64) * 1e-6;
        let input = if translation {
            deskew_translation(scan, v, mid_us, &mut self.deskewed);
            &self.deskewed
        } else {
            scan
        };
        horizontal_points(input, v, opts, &mut self.buf, &mut self.points);
        crate::msg::Pose2 {
            x: v.position.x + v.velocity.x * dt_pos,
            y: v.position.y + v.velocity.y * dt_pos,
            yaw: v.yaw,
        }
    }

    /// The points of the last [`MatchInput::prepare`].
    pub fn points(&self) -> &[nalgebra::Vector2<f64>] {
        &self.points
    }
}

/// One return after levelling.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct LevelSample {
    /// Horizontal bearing in the heading frame, CCW from the vehicle's forward axis, `[0, 2π)`.
    pub bearing_rad: f32,
    /// Horizontal range, metres (`range · cos(elevation)`).
    pub range_m: f32,
}

/// What levelling dropped.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct LevelStats {
    /// Samples kept.
    pub kept: usize,
    /// Dropouts (range 0 or not finite).
    pub dropouts: usize,
    /// Ground hits.
    pub ground: usize,
}

/// Levels `samples` into `out` (cleared first; reuse it between scans to avoid allocating).
///
/// Dropouts are removed here; self-hits (very short ranges) are kept, [`super::min_pool`]
/// ignores them with its own threshold.
pub fn level_into(
    samples: &[ScanSample],
    motion: &ScanMotion,
    opts: &LevelOptions,
    out: &mut Vec<LevelSample>,
) -> LevelStats {
    out.clear();
    let mut stats = LevelStats::default();
    let (sr, cr) = motion.roll.sin_cos();
    let (sp, cp) = motion.pitch.sin_cos();
    // Heading-frame direction of a body beam (c, s, 0) is Ry(pitch)·Rx(roll)·(c, s, 0):
    // x = cp·c + sp·sr·s, y = cr·s, z = -sp·c + cp·sr·s.
    let (cp, sp, cr, sr) = (cp as f32, sp as f32, cr as f32, sr as f32);
    let sp_sr = sp * sr;
    let cp_sr = cp * sr;
    let ground = match (opts.ground_reject, motion.height_agl_m) {
        (true, Some(h)) => Some((
            opts.ground_min_depression_deg.to_radians().sin() as f32,
            h as f32,
            opts.ground_tolerance_m as f32,
        )),
        _ => None,
    };
    let untilted = motion.roll == 0.0 && motion.pitch == 0.0;
    let yaw_rate_per_us = (motion.yaw_rate * 1e-6) as f32;
    for s in samples {
        if !s.is_valid() {
            stats.dropouts += 1;
            continue;
        }
        let skew = (s.offset_us as i64 - motion.reference_offset_us) as f32 * yaw_rate_per_us;
        if untilted {
            // Fast path: the beam is already horizontal.
            out.push(LevelSample {
                bearing_rad: wrap_tau(s.angle_rad + skew),
                range_m: s.range_m,
            });
            continue;
        }
        let (sa, ca) = s.angle_rad.sin_cos();
        let x = cp * ca + sp_sr * sa;
        let y = cr * sa;
        let z = -sp * ca + cp_sr * sa;
        if let Some((min_down, h, tol)) = ground
            && -z > min_down
            && h - s.range_m * -z <= tol
        {
            stats.ground += 1;
            continue;
        }
        let horiz = (x * x + y * y).sqrt();
        out.push(LevelSample {
            bearing_rad: wrap_tau(y.atan2(x) + skew),
            range_m: s.range_m * horiz,
        });
    }
    stats.kept = out.len();
    stats
}

/// Wraps to `[0, 2π)` in f32.
#[inline]
fn wrap_tau(a: f32) -> f32 {
    // One addition for the values levelling meets (within a turn of the range): `rem_euclid`
    // is a libm `fmodf` call on baseline x86-64, once per return.
    let r = if a < 0.0 {
        a + TAU
    } else if a >= TAU {
        a - TAU
    } else {
        return a;
    };
    let r = if (0.0..TAU).contains(&r) {
        r
    } else {
        a.rem_euclid(TAU)
    };
    // rem_euclid (and a + TAU for a tiny negative a) may round up to TAU itself.
    if r >= TAU { 0.0 } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::time::Timestamp;
    use std::f32::consts::{FRAC_PI_2, PI};

    fn sample(angle_rad: f32, range_m: f32, offset_us: u32) -> ScanSample {
        ScanSample {
            angle_rad,
            range_m,
            quality: 40,
            offset_us,
        }
    }

    fn level(samples: &[ScanSample], m: &ScanMotion) -> (Vec<LevelSample>, LevelStats) {
        let mut out = Vec::new();
        let st = level_into(samples, m, &LevelOptions::default(), &mut out);
        (out, st)
    }

    fn ang_close(a: f32, b: f32, tol: f32) -> bool {
        let d = (a - b).rem_euclid(TAU);
        d < tol || TAU - d < tol
    }

    #[test]
    fn wrap_tau_agrees_with_rem_euclid() {
        for k in -40_000..40_000 {
            let a = k as f32 * 1e-3;
            let want = {
                let r = a.rem_euclid(TAU);
                if r >= TAU { 0.0 } else { r }
            };
            let got = wrap_tau(a);
            assert!((0.0..TAU).contains(&got), "{a} -> {got}");
            if (-TAU..2.0 * TAU).contains(&a) {
                // Within a turn of the range: the very same value.
                assert_eq!(got.to_bits(), want.to_bits(), "{a}");
            } else {
                assert!((got - want).abs() <= 4e-6 || (TAU - (got - want).abs()) <= 4e-6);
            }
        }
        assert_eq!(wrap_tau(-1e-9), 0.0);
        assert_eq!(wrap_tau(TAU), 0.0);
        assert_eq!(wrap_tau(1.0), 1.0);
    }

    #[test]
    fn level_attitude_passes_through_and_drops_dropouts() {
        // GIVEN a level vehicle and three samples, one a dropout
        let s = [
            sample(0.3, 2.0, 0),
            sample(1.0, 0.0, 10),
            sample(6.0, 4.0, 20),
        ];
        // WHEN levelled
        let (out, st) = level(&s, &ScanMotion::default());
        // THEN bearings and ranges are unchanged and the dropout is gone
        assert_eq!(
            st,
            LevelStats {
                kept: 2,
                dropouts: 1,
                ground: 0
            }
        );
        assert_eq!(
            out[0],
            LevelSample {
                bearing_rad: 0.3,
                range_m: 2.0
            }
        );
        assert_eq!(
            out[1],
            LevelSample {
                bearing_rad: 6.0,
                range_m: 4.0
            }
        );
    }

    #[test]
    fn pitch_shortens_forward_beams_not_side_beams() {
        // GIVEN 10° nose down, high above the ground (no ground hits)
        let p = 10f64.to_radians();
        let m = ScanMotion {
            pitch: p,
            height_agl_m: Some(100.0),
            ..Default::default()
        };
        let s = [
            sample(0.0, 3.0, 0),
            sample(FRAC_PI_2, 3.0, 0),
            sample(PI, 3.0, 0),
        ];
        // WHEN levelled
        let (out, _) = level(&s, &m);
        // THEN forward and back beams lose cos(pitch), the side beam keeps its range and bearing
        let c = 3.0 * (p.cos() as f32);
        assert!((out[0].range_m - c).abs() < 1e-5, "{:?}", out[0]);
        assert!((out[1].range_m - 3.0).abs() < 1e-5);
        assert!(ang_close(out[1].bearing_rad, FRAC_PI_2, 1e-5));
        assert!((out[2].range_m - c).abs() < 1e-5);
        assert!(ang_close(out[2].bearing_rad, PI, 1e-5));
    }

    #[test]
    fn roll_and_pitch_bend_a_diagonal_bearing() {
        // GIVEN 20° roll and 20° pitch and a beam at 45° (forward-left)
        let (r, p) = (20f64.to_radians(), 20f64.to_radians());
        let m = ScanMotion {
            roll: r,
            pitch: p,
            height_agl_m: None,
            ..Default::default()
        };
        let a = std::f64::consts::FRAC_PI_4;
        let (out, _) = level(&[sample(a as f32, 1.0, 0)], &m);
        // THEN the result matches the rotation Ry(p)·Rx(r) computed independently with nalgebra
        let rot = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::y_axis(), p)
            * nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::x_axis(), r);
        let d = rot * nalgebra::Vector3::new(a.cos(), a.sin(), 0.0);
        let want_bearing = d.y.atan2(d.x) as f32;
        let want_range = (d.x * d.x + d.y * d.y).sqrt() as f32;
        assert!(
            ang_close(out[0].bearing_rad, want_bearing, 1e-5),
            "{:?}",
            out[0]
        );
        assert!((out[0].range_m - want_range).abs() < 1e-5);
    }

    #[test]
    fn ground_hits_are_dropped_obstacles_are_kept() {
        // GIVEN 1.5 m up, pitched 15° nose down: the forward beam meets the ground at 1.5/sin15° = 5.8 m
        let p = 15f64.to_radians();
        let m = ScanMotion {
            pitch: p,
            height_agl_m: Some(1.5),
            ..Default::default()
        };
        let ground_r = (1.5 / p.sin()) as f32;
        let s = [
            sample(0.0, ground_r, 0),       // the ground
            sample(0.0, ground_r - 0.2, 0), // within tolerance of the ground: grass
            sample(0.0, 2.0, 0),            // a wall ahead, well above the ground
            sample(PI, ground_r, 0),        // the back beam points up: never ground
        ];
        // WHEN levelled
        let (out, st) = level(&s, &m);
        // THEN the two ground returns are gone, the wall and the back return remain
        assert_eq!(st.ground, 2);
        assert_eq!(out.len(), 2);
        assert!((out[0].range_m - 2.0 * p.cos() as f32).abs() < 1e-5);
        // AND without an altitude nothing is called ground
        let m2 = ScanMotion {
            height_agl_m: None,
            ..m
        };
        assert_eq!(level(&s, &m2).1.ground, 0);
        // AND with rejection switched off neither
        let mut out2 = Vec::new();
        let off = LevelOptions {
            ground_reject: false,
            ..Default::default()
        };
        assert_eq!(level_into(&s, &m, &off, &mut out2).ground, 0);
    }

    #[test]
    fn small_tilt_never_calls_ground() {
        // GIVEN 1° pitch (below the 2° minimum depression), a long return ahead, 0.5 m up
        let m = ScanMotion {
            pitch: 1f64.to_radians(),
            height_agl_m: Some(0.5),
            ..Default::default()
        };
        let (_, st) = level(&[sample(0.0, 40.0, 0)], &m);
        // THEN it stays an obstacle
        assert_eq!(st.ground, 0);
    }

    #[test]
    fn deskew_adds_yaw_rate_times_offset() {
        // GIVEN a vehicle yawing 1 rad/s CCW, samples 0, 100 and 200 ms into the revolution
        let m = ScanMotion {
            yaw_rate: 1.0,
            ..Default::default()
        };
        let s = [
            sample(1.0, 2.0, 0),
            sample(1.0, 2.0, 100_000),
            sample(TAU - 0.05, 2.0, 200_000),
        ];
        // WHEN levelled with the reference at the scan's start
        let (out, _) = level(&s, &m);
        // THEN each bearing gains offset·rate (wrapped)
        assert!(ang_close(out[0].bearing_rad, 1.0, 1e-6));
        assert!(ang_close(out[1].bearing_rad, 1.1, 1e-5));
        assert!(ang_close(out[2].bearing_rad, 0.15, 1e-5));
        assert!(out.iter().all(|o| (0.0..TAU).contains(&o.bearing_rad)));
        // AND with the reference at the end, the last sample is unchanged and earlier ones lag
        let m_end = ScanMotion {
            reference_offset_us: 200_000,
            ..m
        };
        let (out, _) = level(&s, &m_end);
        assert!(ang_close(out[0].bearing_rad, 0.8, 1e-5));
        assert!(ang_close(out[2].bearing_rad, TAU - 0.05, 1e-5));
    }

    #[test]
    fn motion_from_state_references_the_attitude_time() {
        // GIVEN a scan stamped at 1 s and an attitude received at 1.15 s
        let scan = Scan {
            stamp: Timestamp(1_000_000),
            samples: vec![],
        };
        let state = VehicleState {
            attitude_at: Some(Timestamp(1_150_000)),
            roll: 0.1,
            pitch: -0.2,
            yaw_rate: 0.3,
            position: nalgebra::Vector3::new(1.0, 2.0, 4.4),
            ..Default::default()
        };
        let m = ScanMotion::from_state(&scan, &state);
        // THEN the reference is 150 ms into the scan and the height is z
        assert_eq!(m.reference_offset_us, 150_000);
        assert_eq!((m.roll, m.pitch, m.yaw_rate), (0.1, -0.2, 0.3));
        assert_eq!(m.height_agl_m, Some(4.4));
    }

    #[test]
    fn options_validate() {
        assert!(LevelOptions::default().validate().is_ok());
        let bad = LevelOptions {
            ground_min_depression_deg: 95.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
        let bad = LevelOptions {
            ground_tolerance_m: -1.0,
            ..Default::default()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn match_input_deskews_a_moving_scan_to_the_revolution_middle() {
        // GIVEN a vehicle flying east at 2 m/s, level, heading east, and a wall across its way
        // at x = 5 m; one 180 ms revolution of 360 samples, the state taken at its end (x = 0)
        let period_us = 180_000u64;
        let stamp = Timestamp(10_000_000);
        let v = VehicleState {
            stamp: Timestamp(stamp.0 + period_us),
            position_at: Some(Timestamp(stamp.0 + period_us)),
            attitude_at: Some(Timestamp(stamp.0 + period_us)),
            position: nalgebra::Vector3::new(0.0, 0.0, 2.5),
            velocity: nalgebra::Vector3::new(2.0, 0.0, 0.0),
            ..Default::default()
        };
        let x_at = |offset_us: u64| -2.0 * (period_us - offset_us) as f64 * 1e-6;
        let samples = (0..360u64)
            .map(|k| {
                let offset_us = k * period_us / 360;
                let bearing = k as f64 * std::f64::consts::TAU / 360.0;
                let range = if bearing.cos() > 0.77 {
                    (5.0 - x_at(offset_us)) / bearing.cos()
                } else {
                    0.0
                };
                sample(bearing as f32, range as f32, offset_us as u32)
            })
            .collect();
        let scan = Scan { stamp, samples };
        let mut input = MatchInput::default();
        for translation in [true, false] {
            // WHEN it is prepared for matching
            let pose = input.prepare(&scan, &v, &LevelOptions::default(), translation);
            // THEN the pose is the autopilot's at the middle of the revolution (between the
            // first and the last sample)
            let mid_us = (359 * period_us / 360) / 2;
            assert!((pose.x - x_at(mid_us)).abs() < 1e-9, "{pose:?}");
            let xs: Vec<f64> = input.points().iter().map(|p| p.x).collect();
            assert_eq!(xs.len(), 79, "the wall's samples, bearings within ±39°");
            let (lo, hi) = xs
                .iter()
                .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
            if translation {
                // AND with the translation deskew the wall is one straight line, seen from there
                let want = 5.0 - pose.x;
                assert!(
                    lo > want - 2e-3 && hi < want + 2e-3,
                    "{lo}..{hi}, want {want}"
                );
            } else {
                // AND without it the wall is smeared over the revolution's 0.36 m
                assert!(hi - lo > 0.34, "{lo}..{hi}");
            }
        }
    }
}
