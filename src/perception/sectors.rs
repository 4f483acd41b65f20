//! Eq. 3 of the paper: eight sector distances by thresholded min-pooling.
//!
//! # Convention *(ours; the paper only says each sector "corresponds to a specific direction")*
//! Sectors are fixed in the MAP frame (x east, y north), not the body frame: sector `i` is centred
//! on the direction of action `i` of Eq. 6 ([`crate::policy::Action`]), i.e. on the map bearing
//! `(i - 1)·45°` counter-clockwise from east, and is 45° wide:
//!
//! | sector / action | 0 | 1 | 2 | 3 | 4 | 5 | 6 | 7 |
//! |---|---|---|---|---|---|---|---|---|
//! | move | `[1,-1]` | `[1,0]` | `[1,1]` | `[0,1]` | `[-1,1]` | `[-1,0]` | `[-1,-1]` | `[0,-1]` |
//! | centre bearing | -45° | 0° | 45° | 90° | 135° | 180° | 225° | 270° |
//!
//! The scan is rotated by the vehicle's yaw, so "sector `i` is blocked" means "action `i` moves
//! into it" whatever the heading (the paper's drone keeps its heading, so there the two frames
//! coincide up to a constant). A bearing exactly on a boundary belongs to the sector
//! counter-clockwise of it.

use super::level::LevelSample;
use std::f32::consts::{FRAC_PI_4, FRAC_PI_8};

/// Number of sectors (and of actions).
pub const SECTORS: usize = 8;

/// The sector that contains a map-frame bearing (radians CCW from east, any value).
pub fn sector_of(map_bearing_rad: f64) -> usize {
    sector_of_f32(map_bearing_rad as f32)
}

#[inline]
fn sector_of_f32(b: f32) -> usize {
    let v = (b + FRAC_PI_8) * (1.0 / FRAC_PI_4);
    // Truncation is the floor for v >= 0 (bearings plus heading, the usual case); `floor` is
    // a libm call on baseline x86-64.
    let k = if v >= 0.0 { v as i32 } else { v.floor() as i32 };
    (k + 1).rem_euclid(SECTORS as i32) as usize
}

/// The map-frame bearing of sector `i`'s centre, radians CCW from east, in `(-π, π]`
/// (`i` is taken modulo 8).
pub fn sector_centre_rad(i: usize) -> f64 {
    crate::frames::wrap_pi(((i % SECTORS) as f64 - 1.0) * std::f64::consts::FRAC_PI_4)
}

/// Drops *speckle*: returns closer than `below_m` with no neighbouring return (the sample
/// before or after it in scan order) within `tol_m` of their range. *(ours)* Within 1.5 m a
/// real object of 5 cm or more spans at least two beams of a 1° scan, while a spurious return
/// (dust, a prop, a multipath glint) is usually alone; one such return in a 45° sector would
/// otherwise become that sector's distance. `below_m = 0` disables it.
pub fn drop_speckle(samples: &mut Vec<LevelSample>, below_m: f32, tol_m: f32) {
    let n = samples.len();
    // Most scans have nothing that near: skip the pass and its allocation.
    if below_m <= 0.0 || n < 2 || !samples.iter().any(|s| s.range_m < below_m) {
        return;
    }
    // Neighbours must be adjacent in bearing too: dropouts are not in `samples`, so the next
    // entry may be far round the scan.
    const MAX_GAP_RAD: f32 = 3.0 * std::f32::consts::PI / 180.0;
    let near = |a: &LevelSample, b: &LevelSample| {
        let mut gap = (a.bearing_rad - b.bearing_rad).abs();
        if gap > std::f32::consts::PI {
            gap = std::f32::consts::TAU - gap;
        }
        gap <= MAX_GAP_RAD && (a.range_m - b.range_m).abs() <= tol_m
    };
    let keep: Vec<bool> = (0..n)
        .map(|k| {
            let s = &samples[k];
            s.range_m >= below_m
                || s.range_m.is_nan()
                || near(s, &samples[(k + n - 1) % n])
                || near(s, &samples[(k + 1) % n])
        })
        .collect();
    let mut k = 0;
    samples.retain(|_| {
        k += 1;
        keep[k - 1]
    });
}

/// Eq. 3: `d_i = min(all ranges in sector i, det_range)`.
///
/// `samples` are levelled ([`super::level_into`]), bearings in the heading frame; `heading_rad` is
/// the vehicle's yaw (CCW from east) at the instant those bearings refer to. Ranges below
/// `min_range_m` (hits on the vehicle's own arms and legs) and dropouts (`0`, non-finite) are
/// ignored; a sector with no return reads `det_range_m` (nothing seen = nothing within range).
pub fn min_pool(
    samples: &[LevelSample],
    heading_rad: f64,
    det_range_m: f32,
    min_range_m: f32,
) -> [f32; SECTORS] {
    let mut d = [det_range_m; SECTORS];
    let heading = heading_rad.rem_euclid(std::f64::consts::TAU) as f32;
    for s in samples {
        let r = s.range_m;
        // `r >= min_range_m` is false for NaN, so non-finite junk is skipped too (compares,
        // not `is_finite`, which compiles to a longer bit-class test).
        if !(r >= min_range_m && r > 0.0 && r < f32::INFINITY) {
            continue;
        }
        let i = sector_of_f32(s.bearing_rad + heading);
        if r < d[i] {
            d[i] = r;
        }
    }
    d
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::Action;
    use std::f64::consts::{FRAC_PI_4, PI, TAU};

    fn ls(bearing_rad: f64, range_m: f32) -> LevelSample {
        LevelSample {
            bearing_rad: bearing_rad.rem_euclid(TAU) as f32,
            range_m,
        }
    }

    #[test]
    fn each_action_bearing_lands_in_its_sector_for_any_heading() {
        // GIVEN several headings, and a point straight along each action's map direction
        for &heading in &[0.0, 0.3, FRAC_PI_4, 1.0, PI, -2.0, 5.5, 100.0] {
            for a in Action::ALL {
                let (dx, dy) = a.delta();
                let map_bearing = dy.atan2(dx);
                // WHEN the point is seen from a vehicle with that heading (sensor bearing = map - yaw)
                let d = min_pool(&[ls(map_bearing - heading, 2.0)], heading, 5.0, 0.15);
                // THEN exactly sector a.index() reads 2 m, the others det_range
                for (i, v) in d.iter().enumerate() {
                    let want = if i == a.index() { 2.0 } else { 5.0 };
                    assert!(
                        (v - want).abs() < 1e-6,
                        "heading {heading} action {a:?}: {d:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn speckle_is_dropped_and_real_close_objects_are_kept() {
        // GIVEN far returns every degree, one lone close return, a close two-beam object, and a
        // lone far return (a thin bar at 4 m)
        let mut s: Vec<LevelSample> = (0..360).map(|k| ls((k as f64).to_radians(), 4.5)).collect();
        s[10].range_m = 0.4;
        s[100].range_m = 0.8;
        s[101].range_m = 0.82;
        s[200].range_m = 3.9;
        drop_speckle(&mut s, 1.5, 0.2);
        // THEN only the lone close return is gone
        assert_eq!(s.len(), 359);
        assert!(s.iter().all(|x| x.range_m != 0.4));
        assert!(s.iter().any(|x| x.range_m == 0.8) && s.iter().any(|x| x.range_m == 0.82));
        assert!(s.iter().any(|x| x.range_m == 3.9));
        // AND two close returns far apart in bearing (dropouts between them) are both speckle
        let mut u = vec![ls(0.0, 0.5), ls(1.0, 0.55), ls(2.0, 4.0)];
        drop_speckle(&mut u, 1.5, 0.2);
        assert_eq!(u.len(), 1);
        // AND disabled, nothing is dropped
        let mut t = vec![ls(0.0, 0.3), ls(0.1, 4.0), ls(0.2, 4.0)];
        drop_speckle(&mut t, 0.0, 0.2);
        assert_eq!(t.len(), 3);
    }

    #[test]
    fn sector_boundaries_and_centres() {
        // THEN the centres are (i-1)·45° and each centre maps back to its sector
        assert!((sector_centre_rad(0) + FRAC_PI_4).abs() < 1e-12);
        assert!(sector_centre_rad(1).abs() < 1e-12);
        assert!((sector_centre_rad(5) - PI).abs() < 1e-12);
        for i in 0..SECTORS {
            assert_eq!(sector_of(sector_centre_rad(i)), i);
            // ±22° from the centre stays inside
            assert_eq!(sector_of(sector_centre_rad(i) + 0.384), i);
            assert_eq!(sector_of(sector_centre_rad(i) - 0.384), i);
            // ±23° is in the neighbour
            assert_eq!(sector_of(sector_centre_rad(i) + 0.4014), (i + 1) % 8);
            assert_eq!(sector_of(sector_centre_rad(i) - 0.4014), (i + 7) % 8);
        }
        // east = sector 1, north = 3, west = 5, south = 7, south-east = 0
        assert_eq!(sector_of(0.0), 1);
        assert_eq!(sector_of(PI / 2.0), 3);
        assert_eq!(sector_of(PI), 5);
        assert_eq!(sector_of(-PI), 5);
        assert_eq!(sector_of(-PI / 2.0), 7);
        assert_eq!(sector_of(-FRAC_PI_4), 0);
    }

    #[test]
    fn min_pool_caps_at_det_range_and_takes_the_minimum() {
        // GIVEN returns beyond det_range in sector 1 and two returns in sector 3
        let s = [
            ls(0.0, 12.0),
            ls(0.05, 7.0),
            ls(PI / 2.0, 3.0),
            ls(PI / 2.0 + 0.1, 2.5),
        ];
        // WHEN pooled with det_range 5 at heading 0
        let d = min_pool(&s, 0.0, 5.0, 0.15);
        // THEN sector 1 is capped at 5, sector 3 is the minimum 2.5, empty sectors read 5
        assert_eq!(d, [5.0, 5.0, 5.0, 2.5, 5.0, 5.0, 5.0, 5.0]);
    }

    #[test]
    fn self_hits_and_dropouts_are_ignored() {
        // GIVEN a self-hit, a dropout and a NaN in sector 5, and one real return
        let s = [
            ls(PI, 0.1),
            ls(PI, 0.0),
            ls(PI, f32::NAN),
            ls(PI, f32::INFINITY),
            ls(PI, 4.0),
        ];
        let d = min_pool(&s, 0.0, 5.0, 0.15);
        // THEN only the real return counts
        assert_eq!(d[5], 4.0);
        // AND with only junk the sector is empty = det_range
        let d = min_pool(&s[..4], 0.0, 5.0, 0.15);
        assert_eq!(d[5], 5.0);
    }

    #[test]
    fn heading_rotates_the_scan_into_the_map_frame() {
        // GIVEN the vehicle faces north and sees a wall straight ahead (sensor bearing 0)
        let d = min_pool(&[ls(0.0, 1.0)], PI / 2.0, 5.0, 0.15);
        // THEN the north sector (action 3, [0,1]) is blocked, not the east one
        assert_eq!(d[3], 1.0);
        assert_eq!(d[1], 5.0);
    }
}
