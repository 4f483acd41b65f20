//! One re-planner decision: a typical 360-sample revolution through levelling, Eq. 3
//! min-pooling, the Algorithm 2 filter, the reactive baseline and the setpoint
//! ([`relax::navigator::Navigator::step`]), plus its parts.
//!
//! Run: `cargo bench --bench decision`. Criterion prints the time per decision.

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use relax::msg::{Scan, ScanSample, VehicleState};
use relax::navigator::{Navigator, NavigatorOptions};
use relax::perception::{LevelOptions, NoiseFilter, ScanMotion, level_into, min_pool};
use relax::policy::{Observation, Policy, ReactiveBaseline};
use relax::time::Timestamp;
use std::f64::consts::TAU;
use std::hint::black_box;

/// A revolution from the origin among a few poles and a wall, 360 samples at 1°, with some
/// dropouts (no return beyond 12 m), as the A1 produces at 5.5 Hz.
fn typical_scan() -> Scan {
    let poles = [
        (3.0, 1.0, 0.4),
        (-2.0, 4.0, 0.8),
        (1.0, -2.5, 0.3),
        (6.0, -4.0, 1.0),
    ];
    let samples = (0..360u32)
        .map(|k| {
            let a = k as f64 * TAU / 360.0;
            let (uy, ux) = a.sin_cos();
            let mut best = if ux < -1e-6 { -7.0 / ux } else { f64::INFINITY }; // wall at x = -7
            for &(cx, cy, r) in &poles {
                let b = -(ux * cx + uy * cy);
                let q = cx * cx + cy * cy - r * r;
                let disc = b * b - q;
                if disc >= 0.0 {
                    let t = -b - disc.sqrt();
                    if t > 0.0 && t < best {
                        best = t;
                    }
                }
            }
            ScanSample {
                angle_rad: a as f32,
                range_m: if best < 12.0 { best as f32 } else { 0.0 },
                quality: 47,
                offset_us: k * 505,
            }
        })
        .collect();
    Scan {
        stamp: Timestamp(1_000_000),
        samples,
    }
}

fn state() -> VehicleState {
    VehicleState {
        stamp: Timestamp(1_182_000),
        attitude_at: Some(Timestamp(1_182_000)),
        position: Vector3::new(0.0, 0.0, 4.4),
        roll: 0.03,
        pitch: 0.08,
        yaw: 0.4,
        yaw_rate: 0.05,
        ..Default::default()
    }
}

fn bench(c: &mut Criterion) {
    let scan = typical_scan();
    let st = state();
    let mut nav = Navigator::new(
        NavigatorOptions::default(),
        Box::new(ReactiveBaseline::default()),
    )
    .expect("default options are valid");
    nav.set_target(Vector3::new(20.0, 5.0, 4.4));
    c.bench_function("decision: navigator step, 360 samples, tilted", |b| {
        b.iter(|| black_box(nav.step(black_box(&scan), black_box(&st))))
    });

    let motion = ScanMotion::from_state(&scan, &st);
    let opts = LevelOptions::default();
    let mut buf = Vec::with_capacity(512);
    c.bench_function("part: level_into, 360 samples, tilted", |b| {
        b.iter(|| {
            black_box(level_into(
                black_box(&scan.samples),
                &motion,
                &opts,
                &mut buf,
            ))
        })
    });
    level_into(&scan.samples, &motion, &opts, &mut buf);
    c.bench_function("part: min_pool, 360 samples", |b| {
        b.iter(|| black_box(min_pool(black_box(&buf), 0.4, 5.0, 0.15)))
    });
    let raw = min_pool(&buf, 0.4, 5.0, 0.15);
    let mut f = NoiseFilter::new(5.0);
    c.bench_function("part: noise filter", |b| {
        b.iter(|| black_box(f.apply(black_box(raw))))
    });
    let mut p = ReactiveBaseline::default();
    let obs = Observation {
        direction: [20.0, 5.0, 0.0],
        sectors: raw,
    };
    c.bench_function("part: reactive baseline", |b| {
        b.iter(|| black_box(p.act(black_box(&obs))))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
