//! Localization in a synthetic saved map: tracking, a displaced start, global search, and
//! divergence on scans the map does not explain.

use nalgebra::Vector2;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use relax::mapping::localizer::{LocStatus, Localizer, LocalizerOptions, propagate, relative};
use relax::mapping::{Cell, MapImage};
use relax::msg::Pose2;
use relax::time::Timestamp;
use std::f64::consts::{PI, TAU};

const RES: f64 = 0.05;

fn wrap(a: f64) -> f64 {
    let r = a.rem_euclid(TAU);
    if r > PI { r - TAU } else { r }
}

/// Sets every cell whose centre lies in `[x0, x1] x [y0, y1]`.
fn fill(m: &mut MapImage, x0: f64, y0: f64, x1: f64, y1: f64, c: Cell) {
    for iy in 0..m.height as i64 {
        for ix in 0..m.width as i64 {
            let (x, y) = m.cell_center(ix, iy);
            if x >= x0 && x <= x1 && y >= y0 && y <= y1 {
                m.set(ix, iy, c);
            }
        }
    }
}

/// A 20 m x 15 m room (interior [0, 20] x [0, 15]) with pillars and wall stubs, no symmetry;
/// unknown outside.
fn room() -> MapImage {
    let mut m = MapImage::new(420, 320, RES, [-0.5, -0.5, 0.0], Cell::Unknown);
    fill(&mut m, 0.0, 0.0, 20.0, 15.0, Cell::Free);
    let o = Cell::Occupied;
    fill(&mut m, -0.1, -0.1, 0.0, 15.1, o);
    fill(&mut m, 20.0, -0.1, 20.1, 15.1, o);
    fill(&mut m, -0.1, -0.1, 20.1, 0.0, o);
    fill(&mut m, -0.1, 15.0, 20.1, 15.1, o);
    fill(&mut m, 4.0, 4.0, 4.4, 4.4, o);
    fill(&mut m, 9.0, 11.0, 9.4, 11.4, o);
    fill(&mut m, 15.0, 6.0, 15.4, 6.4, o);
    fill(&mut m, 12.5, 3.0, 13.1, 3.3, o);
    fill(&mut m, 0.0, 8.0, 5.0, 8.1, o);
    fill(&mut m, 16.0, 11.0, 16.1, 15.0, o);
    m
}

/// An 8 m x 6 m empty room at the same place (for scans the big map does not explain).
fn other_room() -> MapImage {
    let mut m = MapImage::new(420, 320, RES, [-0.5, -0.5, 0.0], Cell::Unknown);
    fill(&mut m, 3.0, 3.0, 11.0, 9.0, Cell::Free);
    let o = Cell::Occupied;
    fill(&mut m, 2.9, 2.9, 3.0, 9.1, o);
    fill(&mut m, 11.0, 2.9, 11.1, 9.1, o);
    fill(&mut m, 2.9, 2.9, 11.1, 3.0, o);
    fill(&mut m, 2.9, 9.0, 11.1, 9.1, o);
    m
}

/// Distance along the ray from `o` in direction `a` to the first occupied cell (DDA grid walk),
/// measured to the plane through that cell's centre parallel to the face the ray entered by:
/// the wall surface runs through the centres of its outermost cells, as in a map the mapper
/// built from scans (the cell a beam ends in holds the surface). Measuring to the cell face
/// instead biases the matcher by up to half a cell where only one wall is in range.
fn ray(m: &MapImage, o: Vector2<f64>, a: f64, max: f64) -> Option<f64> {
    let d = Vector2::new(a.cos(), a.sin());
    let (mut ix, mut iy) = m.world_to_cell_unbounded(o.x, o.y);
    let (sx, sy) = (
        if d.x > 0.0 { 1 } else { -1 },
        if d.y > 0.0 { 1 } else { -1 },
    );
    let edge = |i: i64, s: i64, org: f64| org + (i + if s > 0 { 1 } else { 0 }) as f64 * RES;
    let mut tx = if d.x.abs() < 1e-12 {
        f64::INFINITY
    } else {
        (edge(ix, sx, m.origin[0]) - o.x) / d.x
    };
    let mut ty = if d.y.abs() < 1e-12 {
        f64::INFINITY
    } else {
        (edge(iy, sy, m.origin[1]) - o.y) / d.y
    };
    let (dtx, dty) = (RES / d.x.abs(), RES / d.y.abs());
    loop {
        let (t, half);
        if tx < ty {
            (t, half) = (tx, 0.5 * dtx);
            tx += dtx;
            ix += sx;
        } else {
            (t, half) = (ty, 0.5 * dty);
            ty += dty;
            iy += sy;
        }
        if t > max {
            return None;
        }
        match m.get(ix, iy) {
            Some(Cell::Occupied) => return Some(t + half.min(RES)),
            Some(_) => {}
            None => return None,
        }
    }
}

fn gauss(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-12);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
}

/// 360 beams from `pose`, 12 m range, 1 cm range noise; robot-frame end points.
fn scan(m: &MapImage, pose: Pose2, rng: &mut ChaCha8Rng) -> Vec<Vector2<f64>> {
    let o = Vector2::new(pose.x, pose.y);
    (0..360)
        .filter_map(|k| {
            let a = k as f64 / 360.0 * TAU;
            let r = ray(m, o, pose.yaw + a, 12.0)? + 0.01 * gauss(rng);
            Some(Vector2::new(a.cos() * r, a.sin() * r))
        })
        .collect()
}

fn err(a: Pose2, b: Pose2) -> (f64, f64) {
    ((a.x - b.x).hypot(a.y - b.y), wrap(a.yaw - b.yaw).abs())
}

fn localizer() -> (MapImage, Localizer) {
    let m = room();
    let loc = Localizer::from_map(&m, LocalizerOptions::default()).expect("valid map");
    (m, loc)
}

fn truth(k: usize) -> Pose2 {
    let k = k as f64;
    Pose2 {
        x: 2.0 + 0.2 * k,
        y: 6.0 + (k * 0.1).sin(),
        yaw: wrap(0.3 * (k * 0.07).sin() + 0.02 * k),
    }
}

#[test]
fn tracks_a_trajectory() {
    let (m, mut loc) = localizer();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    loc.set_pose(truth(0));
    let mut est = truth(0);
    let mut worst = (0.0f64, 0.0f64);
    for k in 1..60 {
        let t = truth(k);
        let mut d = relative(truth(k - 1), t);
        // Odometry with 1 cm and 0.3 degree noise per step.
        d.x += 0.01 * gauss(&mut rng);
        d.y += 0.01 * gauss(&mut rng);
        d.yaw += 0.005 * gauss(&mut rng);
        let hint = propagate(est, d);
        let out = loc.update(
            Timestamp(k as u64 * 100_000),
            &scan(&m, t, &mut rng),
            Some(hint),
        );
        assert_eq!(out.status, LocStatus::Tracking, "step {k}: {out:?}");
        assert!(out.quality > 50, "step {k}: {out:?}");
        assert_eq!(out.reset_counter, 1);
        est = out.pose;
        let (et, er) = err(est, t);
        worst = (worst.0.max(et), worst.1.max(er));
        assert!(
            et < 0.05 && er < 1f64.to_radians(),
            "step {k}: {out:?} vs {t:?}"
        );
    }
    eprintln!(
        "worst error {:.3} m {:.3} deg",
        worst.0,
        worst.1.to_degrees()
    );
}

#[test]
fn displaced_start_converges() {
    let (m, mut loc) = localizer();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let t = Pose2 {
        x: 7.0,
        y: 5.0,
        yaw: 0.4,
    };
    loc.set_pose(Pose2 {
        x: t.x + 0.35,
        y: t.y - 0.35,
        yaw: t.yaw + 10f64.to_radians(),
    });
    let mut last = None;
    for k in 0..4 {
        last = Some(loc.update(Timestamp(k), &scan(&m, t, &mut rng), None));
    }
    let out = last.unwrap();
    let (et, er) = err(out.pose, t);
    assert_eq!(out.status, LocStatus::Tracking, "{out:?}");
    assert!(et < 0.05 && er < 1f64.to_radians(), "{out:?}");
}

#[test]
fn global_search_finds_pose() {
    let (m, mut loc) = localizer();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    assert!(loc.global_search(&[Vector2::new(1.0, 0.0); 5]).is_none());
    assert_eq!(
        loc.reset_counter(),
        0,
        "a failed search leaves the localizer alone"
    );
    for t in [
        Pose2 {
            x: 6.3,
            y: 9.7,
            yaw: 2.0,
        },
        Pose2 {
            x: 17.2,
            y: 3.1,
            yaw: -0.7,
        },
    ] {
        let before = loc.reset_counter();
        let pts = scan(&m, t, &mut rng);
        let (p, fit) = loc.global_search(&pts).expect("found");
        let (et, er) = err(p, t);
        eprintln!(
            "global search error {et:.3} m {:.2} deg fit {fit:.2}",
            er.to_degrees()
        );
        assert!(et < 0.2 && er < 0.05, "{p:?} (fit {fit}) vs {t:?}");
        assert!(fit > 0.8, "{fit}");
        assert_eq!(loc.reset_counter(), before.wrapping_add(1));
        let out = loc.update(Timestamp(1), &pts, None);
        assert_eq!(out.status, LocStatus::Tracking, "{out:?}");
    }
}

#[test]
fn other_room_degrades_then_diverges_until_reset() {
    let (m, mut loc) = localizer();
    let other = other_room();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let t = Pose2 {
        x: 6.0,
        y: 6.0,
        yaw: 0.2,
    };
    loc.set_pose(t);
    let ok = loc.update(Timestamp(0), &scan(&m, t, &mut rng), None);
    assert_eq!(ok.status, LocStatus::Tracking, "{ok:?}");
    let n = loc.options().diverge_after as u64;
    for k in 1..=n {
        let out = loc.update(Timestamp(k), &scan(&other, t, &mut rng), Some(t));
        let want = if k < n {
            LocStatus::Degraded
        } else {
            LocStatus::Diverged
        };
        assert_eq!(out.status, want, "bad scan {k}: {out:?}");
        assert_eq!(out.quality, 0);
        assert_eq!(out.pose, t, "the hint is kept");
    }
    // Diverged is sticky, even when the scans fit again.
    let out = loc.update(Timestamp(10), &scan(&m, t, &mut rng), Some(t));
    assert_eq!(out.status, LocStatus::Diverged);
    // Re-initialising clears it and counts.
    let before = loc.reset_counter();
    loc.set_pose(t);
    let out = loc.update(Timestamp(11), &scan(&m, t, &mut rng), Some(t));
    assert_eq!(out.status, LocStatus::Tracking, "{out:?}");
    assert_eq!(out.reset_counter, before.wrapping_add(1));
}

#[test]
fn unmapped_wall_degrades_single_bad_scan() {
    let (m, mut loc) = localizer();
    let mut world = m.clone();
    // A big obstacle wall close in front and to the left that the map does not have.
    fill(&mut world, 7.0, 2.0, 7.1, 13.0, Cell::Occupied);
    fill(&mut world, 4.0, 7.0, 7.0, 7.1, Cell::Occupied);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let t = Pose2 {
        x: 6.0,
        y: 6.0,
        yaw: 0.0,
    };
    loc.set_pose(t);
    let bad = loc.update(Timestamp(1), &scan(&world, t, &mut rng), Some(t));
    assert_eq!(bad.status, LocStatus::Degraded, "{bad:?}");
    assert!(bad.inlier_fraction < 0.5, "{bad:?}");
    // One good scan recovers.
    let good = loc.update(Timestamp(2), &scan(&m, t, &mut rng), Some(t));
    assert_eq!(good.status, LocStatus::Tracking, "{good:?}");
}

#[test]
fn jump_beyond_limit_keeps_hint() {
    let m = room();
    let opts = LocalizerOptions {
        max_jump_m: 0.1,
        ..Default::default()
    };
    let mut loc = Localizer::from_map(&m, opts).expect("valid map");
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let t = Pose2 {
        x: 10.0,
        y: 7.0,
        yaw: 1.0,
    };
    loc.set_pose(t);
    let first = loc.update(Timestamp(1), &scan(&m, t, &mut rng), Some(t));
    assert_eq!(first.status, LocStatus::Tracking, "{first:?}");
    // The hint is 0.25 m off: the scan pulls the match back to the truth, a jump above 0.1 m.
    let hint = Pose2 { x: 10.25, ..t };
    let out = loc.update(Timestamp(2), &scan(&m, t, &mut rng), Some(hint));
    assert_eq!(out.status, LocStatus::Degraded, "{out:?}");
    assert!(out.jump_m > 0.1, "{out:?}");
    assert_eq!(out.pose, hint);
    // With the default limit the same scan is accepted.
    let mut loose = Localizer::from_map(&m, LocalizerOptions::default()).expect("valid map");
    loose.set_pose(t);
    loose.update(Timestamp(1), &scan(&m, t, &mut rng), Some(t));
    let ok = loose.update(Timestamp(2), &scan(&m, t, &mut rng), Some(hint));
    assert_eq!(ok.status, LocStatus::Tracking, "{ok:?}");
    assert!(err(ok.pose, t).0 < 0.05, "{ok:?}");
}
