//! The planners on the benchmark map files of data/maps:
//! loading through `mapping::map_file`, and no returned path touching the inflated obstacles.

use std::path::Path;

use relax::planning::api::{PlanOptions, plan_on_grid};
use relax::planning::bench::load_bench_map;
use relax::planning::inflate::{CostGrid, InflateOptions};

#[test]
fn rects24_rrt_connect_and_astar_paths_are_free() {
    let yaml = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/maps/rects24_s1.yaml");
    let m = load_bench_map(&yaml).unwrap();
    assert_eq!((m.grid.width, m.grid.height), (1000, 1000));
    assert!((m.start[0] - 0.55).abs() < 1e-9 && (m.goal[1] - 99.45).abs() < 1e-9);
    let f = m.grid.occupied_fraction();
    assert!((0.23..0.25).contains(&f), "{f}");
    let grid = CostGrid::new(&m.grid, &InflateOptions::default(), None).unwrap();
    for name in ["rrt-connect", "astar"] {
        let p = plan_on_grid(&grid, m.start, m.goal, name, &PlanOptions::default()).unwrap();
        for path in [&p.raw, &p.shortcut, &p.waypoints] {
            for w in path.windows(2) {
                let n = ((w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) / 0.002).ceil() as usize;
                for i in 0..=n.max(1) {
                    let t = i as f64 / n.max(1) as f64;
                    let q = [
                        w[0][0] + (w[1][0] - w[0][0]) * t,
                        w[0][1] + (w[1][1] - w[0][1]) * t,
                    ];
                    assert!(grid.is_free(q), "{name}: {q:?}");
                }
            }
        }
        assert!(p.length_m >= 99.45f64.hypot(99.45) - 0.55f64.hypot(0.55) - 1e-6);
    }
}
