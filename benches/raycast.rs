//! Ray casts on the farm: ns per ray for the 2D cast and for a full lidar measurement.
//!
//! `cargo bench --bench raycast`. Besides criterion's report (throughput in rays/s), it prints
//! a plain "ns per ray" line from a simple timed loop.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use relax::sim::lidar_model::{LidarModel, LidarNoise, LidarPose};
use relax::sim::scenario::Scenario;
use std::hint::black_box;
use std::time::Instant;

const RAYS: usize = 360;

/// Sensor positions along the route through the farm's gates.
fn poses() -> Vec<[f64; 2]> {
    let route = [
        [0.0, 0.0],
        [6.0, 0.0],
        [21.0, 7.0],
        [36.0, -7.0],
        [51.0, 5.0],
        [66.0, 0.0],
        [72.0, 0.0],
    ];
    let mut out = Vec::new();
    for w in route.windows(2) {
        for k in 0..8 {
            let t = k as f64 / 8.0;
            out.push([
                w[0][0] + (w[1][0] - w[0][0]) * t,
                w[0][1] + (w[1][1] - w[0][1]) * t,
            ]);
        }
    }
    out
}

fn bench(c: &mut Criterion) {
    let farm = Scenario::builtin("farm").expect("builtin farm parses");
    let world = farm.world(0);
    let poses = poses();
    let angles: Vec<f64> = (0..RAYS)
        .map(|i| i as f64 * std::f64::consts::TAU / RAYS as f64)
        .collect();
    let max = farm.lidar.max_range_m;

    // Plain ns-per-ray figure.
    let reps = 20;
    let t0 = Instant::now();
    let mut hits = 0usize;
    for _ in 0..reps {
        for p in &poses {
            for &a in &angles {
                hits += black_box(world.ray_cast(*p, a, max)).is_some() as usize;
            }
        }
    }
    let n = (reps * poses.len() * RAYS) as f64;
    println!(
        "farm ({} obstacles): World::ray_cast {:.1} ns per ray ({:.0}% hit)",
        world.obstacles().len(),
        t0.elapsed().as_nanos() as f64 / n,
        100.0 * hits as f64 / n
    );
    // The same rays among the obstacles near each pose (what LidarModel does).
    let t0 = Instant::now();
    let mut near = Vec::new();
    for _ in 0..reps {
        for p in &poses {
            near.clear();
            world.obstacles_near(*p, max + 1.0, &mut near);
            for &a in &angles {
                let dir = [a.cos(), a.sin()];
                black_box(world.ray_cast_among(&near, *p, dir, max, |_, t, _| Some(t.max(0.0))));
            }
        }
    }
    println!(
        "farm: World::ray_cast_among (near list per pose) {:.1} ns per ray",
        t0.elapsed().as_nanos() as f64 / n
    );
    let mut model = LidarModel::new(LidarNoise::default(), 1);
    let t0 = Instant::now();
    for _ in 0..reps {
        for p in &poses {
            let pose = LidarPose {
                x: p[0],
                y: p[1],
                z: 2.5,
                roll: 0.02,
                pitch: 0.05,
                yaw: 0.3,
            };
            for &a in &angles {
                black_box(model.measure(&world, &pose, a));
            }
        }
    }
    println!(
        "farm: LidarModel::measure {:.1} ns per ray",
        t0.elapsed().as_nanos() as f64 / n
    );

    // Episode reset cost: building the world for a seed (bars, path checks, grid).
    let t0 = Instant::now();
    for seed in 0..20 {
        black_box(farm.world(seed));
    }
    println!(
        "farm: Scenario::world(seed) {:.2} ms per call",
        t0.elapsed().as_secs_f64() * 1e3 / 20.0
    );

    let mut g = c.benchmark_group("farm");
    g.throughput(Throughput::Elements((poses.len() * RAYS) as u64));
    g.bench_function("ray_cast", |b| {
        b.iter(|| {
            let mut s = 0.0;
            for p in &poses {
                for &a in &angles {
                    if let Some((d, _)) = world.ray_cast(*p, a, max) {
                        s += d;
                    }
                }
            }
            black_box(s)
        })
    });
    g.bench_function("lidar_measure", |b| {
        let mut model = LidarModel::new(LidarNoise::default(), 2);
        b.iter(|| {
            let mut s = 0.0f32;
            for p in &poses {
                let pose = LidarPose {
                    x: p[0],
                    y: p[1],
                    z: 2.5,
                    roll: 0.02,
                    pitch: 0.05,
                    yaw: 0.3,
                };
                for &a in &angles {
                    s += model.measure(&world, &pose, a).0;
                }
            }
            black_box(s)
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
