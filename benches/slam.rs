//! Mapper throughput on a synthetic room: one scan match (3 levels, Hector's 3/3/5 iterations)
//! and one map update, 360 beams. `cargo bench --bench slam`.

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector2;
use relax::mapping::grid::UpdateOptions;
use relax::mapping::matcher::{MatcherOptions, match_scan};
use relax::mapping::pyramid::MapPyramid;
use relax::msg::Pose2;
use std::hint::black_box;

/// Robot-frame end points of 360 beams inside an axis-aligned 8 m x 6 m box with a pillar.
fn box_scan(pose: Pose2) -> Vec<Vector2<f64>> {
    let v = Vector2::new;
    let segs = [
        (v(-4.0, -3.0), v(4.0, -3.0)),
        (v(4.0, -3.0), v(4.0, 3.0)),
        (v(4.0, 3.0), v(-4.0, 3.0)),
        (v(-4.0, 3.0), v(-4.0, -3.0)),
        (v(1.5, 0.8), v(2.1, 0.8)),
        (v(2.1, 0.8), v(2.1, 1.6)),
    ];
    let o = v(pose.x, pose.y);
    (0..360)
        .filter_map(|k| {
            let a = (k as f64).to_radians();
            let d = v((pose.yaw + a).cos(), (pose.yaw + a).sin());
            let t = segs
                .iter()
                .filter_map(|(p, q)| {
                    let e = q - p;
                    let den = -d.x * e.y + d.y * e.x;
                    if den.abs() < 1e-12 {
                        return None;
                    }
                    let w = p - o;
                    let t = (-w.x * e.y + w.y * e.x) / den;
                    let u = (d.x * w.y - d.y * w.x) / den;
                    (t > 0.0 && (0.0..=1.0).contains(&u)).then_some(t)
                })
                .fold(f64::INFINITY, f64::min);
            t.is_finite().then(|| v(a.cos() * t, a.sin() * t))
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let origin = Pose2::default();
    let scan = box_scan(origin);
    let mut pyr = MapPyramid::new(1024, 0.05, Vector2::zeros(), 3, UpdateOptions::default());
    for _ in 0..3 {
        pyr.insert_scan(Vector2::zeros(), &scan);
    }
    let guess = Pose2 {
        x: 0.1,
        y: -0.05,
        yaw: 0.05,
    };
    let opts = MatcherOptions::default();
    c.bench_function("match_scan_360_beams_3_levels", |b| {
        b.iter(|| match_scan(black_box(&pyr), black_box(&scan), guess, &opts))
    });
    c.bench_function("insert_scan_360_beams_3_levels", |b| {
        b.iter(|| pyr.insert_scan(black_box(Vector2::zeros()), black_box(&scan)))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
