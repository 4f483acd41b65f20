//! End-to-end properties of the planners on small benchmark maps: no returned path (raw,
//! shortcut or resampled) touches an inflated obstacle under dense sampling, results are
//! deterministic by seed, and the edge cases fail or succeed as documented.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use relax::planning::api::{PLANNER_NAMES, PlanOptions, make_planner, plan_on_grid, plan_on_map};
use relax::planning::bench::{MapKind, generate_map_with};
use relax::planning::grid::{CellClass, OccGrid};
use relax::planning::inflate::{CostGrid, InflateOptions, UnknownPolicy};
use relax::planning::{Budget, PlanError, Point, Problem, validate};

/// Every point of every segment, sampled every 0.02 cell, is free.
fn assert_dense_free(grid: &CostGrid, path: &[Point], what: &str) {
    assert!(!path.is_empty(), "{what}: empty path");
    for w in path.windows(2) {
        let len_cells = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) / grid.resolution();
        let n = (len_cells / 0.02).ceil().max(1.0) as usize;
        for i in 0..=n {
            let t = i as f64 / n as f64;
            let p = [
                w[0][0] + (w[1][0] - w[0][0]) * t,
                w[0][1] + (w[1][1] - w[0][1]) * t,
            ];
            assert!(grid.is_free(p), "{what}: {p:?} on {w:?} is blocked");
        }
    }
}

fn opts(seed: u64) -> PlanOptions {
    PlanOptions {
        seed,
        max_iterations: 400_000,
        ..PlanOptions::default()
    }
}

#[test]
fn no_planner_crosses_inflated_obstacles() {
    for kind in [MapKind::Rects24, MapKind::Rects41, MapKind::Maze] {
        // Small dense rectangle maps only stay connected at a small radius.
        let radius = if kind == MapKind::Maze { 0.3 } else { 0.1 };
        let m = generate_map_with(kind, 2, 150, radius);
        let inflate = InflateOptions {
            vehicle_radius_m: radius,
            ..InflateOptions::default()
        };
        let grid = CostGrid::new(&m.grid, &inflate, Some(m.start)).unwrap();
        for name in PLANNER_NAMES {
            let seeds: &[u64] = if name.starts_with("rrt") {
                &[1, 2, 3]
            } else {
                &[1]
            };
            for &seed in seeds {
                let what = format!("{kind:?}/{name}/{seed}");
                let o = PlanOptions {
                    inflate,
                    ..opts(seed)
                };
                let p = plan_on_grid(&grid, m.start, m.goal, name, &o)
                    .unwrap_or_else(|e| panic!("{what}: {e}"));
                assert_eq!(p.raw[0], m.start, "{what}");
                assert_eq!(*p.raw.last().unwrap(), m.goal, "{what}");
                assert_dense_free(&grid, &p.raw, &what);
                assert_dense_free(&grid, &p.shortcut, &what);
                assert_dense_free(&grid, &p.waypoints, &what);
                for w in p.waypoints.windows(2) {
                    assert!((w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) <= 1.0 + 1e-9);
                }
            }
        }
    }
}

#[test]
fn astar_is_no_longer_than_sampling_planners_and_dijkstra_agrees() {
    let m = generate_map_with(MapKind::Rects24, 5, 120, 0.3);
    let grid = CostGrid::new(&m.grid, &InflateOptions::default(), None).unwrap();
    let a = plan_on_grid(&grid, m.start, m.goal, "astar", &opts(1)).unwrap();
    let d = plan_on_grid(&grid, m.start, m.goal, "dijkstra", &opts(1)).unwrap();
    assert!((a.raw_length_m - d.raw_length_m).abs() < 1e-6);
    let t = plan_on_grid(&grid, m.start, m.goal, "theta-star", &opts(1)).unwrap();
    assert!(t.raw_length_m <= a.raw_length_m + 1e-9);
    for name in ["rrt", "rrt-connect", "rrt-star"] {
        let r = plan_on_grid(&grid, m.start, m.goal, name, &opts(1)).unwrap();
        // Any-angle paths can beat the 8-connected optimum by at most 1 - cos(22.5°) ~ 7.6%.
        assert!(r.raw_length_m >= a.raw_length_m * 0.92, "{name}");
    }
}

#[test]
fn deterministic_by_seed() {
    let m = generate_map_with(MapKind::Maze, 4, 150, 0.3);
    let grid = CostGrid::new(&m.grid, &InflateOptions::default(), None).unwrap();
    for name in ["rrt", "rrt-connect", "rrt-star"] {
        let a = plan_on_grid(&grid, m.start, m.goal, name, &opts(7)).unwrap();
        let b = plan_on_grid(&grid, m.start, m.goal, name, &opts(7)).unwrap();
        assert_eq!(a, b, "{name}");
        let c = plan_on_grid(&grid, m.start, m.goal, name, &opts(8)).unwrap();
        assert_ne!(a.raw, c.raw, "{name}: seeds 7 and 8 gave the same path");
    }
}

#[test]
fn rrt_star_refinement_never_gets_longer() {
    let m = generate_map_with(MapKind::Rects24, 6, 150, 0.3);
    let grid = CostGrid::new(&m.grid, &InflateOptions::default(), None).unwrap();
    let first = plan_on_grid(&grid, m.start, m.goal, "rrt-star", &opts(3)).unwrap();
    let refined = plan_on_grid(
        &grid,
        m.start,
        m.goal,
        "rrt-star",
        &PlanOptions {
            refine_iterations: 3000,
            ..opts(3)
        },
    )
    .unwrap();
    assert!(refined.raw_length_m <= first.raw_length_m + 1e-9);
    assert!(refined.iterations > first.iterations);
}

fn drawn(rows: &[&str], res: f64) -> OccGrid {
    let h = rows.len();
    let w = rows[0].len();
    let mut cells = vec![CellClass::Free; w * h];
    for (i, line) in rows.iter().enumerate() {
        for (c, ch) in line.chars().enumerate() {
            cells[(h - 1 - i) * w + c] = if ch == '#' {
                CellClass::Occupied
            } else {
                CellClass::Free
            };
        }
    }
    OccGrid::new(w, h, res, [0.0; 3], cells).unwrap()
}

fn no_radius() -> PlanOptions {
    PlanOptions {
        inflate: InflateOptions {
            vehicle_radius_m: 0.0,
            margin_m: 0.0,
            unknown: UnknownPolicy::Occupied,
        },
        ..opts(1)
    }
}

#[test]
fn one_cell_l_corridor() {
    let map = drawn(
        &[
            "##########",
            "########.#",
            "########.#",
            "########.#",
            "#........#",
            "##########",
        ],
        1.0,
    );
    let (from, to) = ([1.5, 1.5], [8.5, 4.5]);
    let grid = CostGrid::new(&map, &no_radius().inflate, None).unwrap();
    for name in PLANNER_NAMES {
        let p = plan_on_map(&map, from, to, name, &no_radius())
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_dense_free(&grid, &p.raw, name);
        assert_dense_free(&grid, &p.shortcut, name);
        // Shortcutting keeps exactly the corner.
        assert_eq!(p.shortcut.len(), 3, "{name}: {:?}", p.shortcut);
        // Cutting the inside corner of the L can beat the centre line (10 m) down to ~9.07 m.
        assert!(
            p.length_m > 9.0 && p.length_m < 10.5,
            "{name}: {}",
            p.length_m
        );
    }
}

#[test]
fn start_equals_goal() {
    let map = drawn(&["....", "....", "...."], 1.0);
    for name in PLANNER_NAMES {
        let p = plan_on_map(&map, [1.5, 1.5], [1.5, 1.5], name, &no_radius()).unwrap();
        assert_eq!(p.length_m, 0.0, "{name}");
        assert_eq!(p.waypoints[0], [1.5, 1.5]);
        assert_eq!(*p.waypoints.last().unwrap(), [1.5, 1.5]);
    }
}

#[test]
fn goal_behind_a_wall_is_disconnected() {
    let mut rows = vec!["....#....".to_string(); 9];
    rows[0] = "....#....".into();
    let rows: Vec<&str> = rows.iter().map(|s| s.as_str()).collect();
    let map = drawn(&rows, 1.0);
    for name in PLANNER_NAMES {
        let r = plan_on_map(&map, [0.5, 0.5], [8.5, 8.5], name, &no_radius());
        assert_eq!(
            r.unwrap_err(),
            PlanError::NoPath { disconnected: true },
            "{name}"
        );
    }
    // Without the precheck, planners spend their budget, then the flood fill classifies.
    let o = PlanOptions {
        precheck_connectivity: false,
        max_iterations: 2000,
        ..no_radius()
    };
    for name in PLANNER_NAMES {
        let r = plan_on_map(&map, [0.5, 0.5], [8.5, 8.5], name, &o);
        assert_eq!(
            r.unwrap_err(),
            PlanError::NoPath { disconnected: true },
            "{name}"
        );
    }
    // A planner on its own reports an exhausted budget.
    let grid = CostGrid::new(&map, &no_radius().inflate, None).unwrap();
    let problem = Problem {
        grid: &grid,
        start: [0.5, 0.5],
        goal: [8.5, 8.5],
    };
    let mut p = make_planner("rrt-connect", &no_radius()).unwrap();
    let budget = Budget {
        max_iterations: 500,
        ..Budget::default()
    };
    let r = p.plan(&problem, &mut ChaCha8Rng::seed_from_u64(1), &budget);
    assert_eq!(
        r.unwrap_err(),
        PlanError::NoPath {
            disconnected: false
        }
    );
    assert!(!validate::connected(&grid, problem.start, problem.goal));
}

#[test]
fn endpoint_errors_from_plan_on_map() {
    let m = generate_map_with(MapKind::Maze, 1, 100, 0.3);
    let o = PlanOptions::default();
    // (2.2, 0.5) m is cell (22, 5): in the first east wall band or its inflation when closed.
    let wall = (0..m.grid.width)
        .find(|&c| m.grid.cells[m.grid.index(c, 5)] == CellClass::Occupied)
        .unwrap();
    let p_wall = m.grid.cell_center(wall, 5);
    assert!(matches!(
        plan_on_map(&m.grid, p_wall, m.goal, "astar", &o),
        Err(PlanError::InObstacle { .. })
    ));
    let p_near = m.grid.cell_center(wall - 1, 5);
    assert!(matches!(
        plan_on_map(&m.grid, m.start, p_near, "astar", &o),
        Err(PlanError::InInflation { .. })
    ));
    assert!(matches!(
        plan_on_map(&m.grid, m.start, [50.0, 5.0], "astar", &o),
        Err(PlanError::OutsideMap { .. })
    ));
}
