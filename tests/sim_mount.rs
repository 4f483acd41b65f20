//! The lidar's mounting, end to end: the SITL's A1 mounted turned, upside down and off the
//! vehicle's centre (the scenario's `[lidar] mount`), relaxd told the same (`[lidar.mount]`),
//! real RPLiDAR bytes between them. With the right configuration the scan is right in the body
//! frame and the mission flies; with a wrong one the obstacles are somewhere else.

use relax::config::Config;
use relax::flight::Flight;
use relax::frames::LidarMount;
use relax::lidar::{LidarOptions, LidarSession};
use relax::msg::Scan;
use relax::route::RoutePlanner;
use relax::sim::lockstep::{LockstepOptions, LockstepRun, run_mission};
use relax::sim::report::SimOutcome;
use relax::sim::scenario::Scenario;
use relax::sim::sitl::{Sitl, SitlOptions};
use relax::time::Timestamp;
use std::path::Path;
use std::time::Duration;

/// Turned 135° counter-clockwise, upside down, 0.1 m forward and 0.05 m left of the centre.
const MOUNT: LidarMount = LidarMount {
    yaw_deg: 135.0,
    upside_down: true,
    x_m: 0.1,
    y_m: 0.05,
};

/// One pole 3 m ahead and 1 m left of a vehicle on the ground facing east, and a noiseless A1
/// mounted as `mount`.
fn pole_scenario(mount: LidarMount) -> Scenario {
    let text = "name = \"pole\"\n\
        [bounds]\nmin = [-10.0, -10.0]\nmax = [10.0, 10.0]\n\
        [start]\nx = 0.0\ny = 0.0\nyaw = 0.0\n\
        [target]\nx = 5.0\ny = 0.0\n\
        [lidar]\nrange_sigma_rel = 0.0\nrange_sigma_min_m = 0.0\ndropout_prob = 0.0\n\
        spurious_prob = 0.0\ngrazing_start_deg = 90.0\n\
        [[obstacle]]\nname = \"pole\"\nkind = \"pole\"\nshape = \"pole\"\n\
        center = [3.0, 1.0]\nradius = 0.1\n";
    let mut sc = Scenario::parse(text, "pole.toml").expect("valid scenario");
    sc.lidar.mount = mount;
    sc
}

/// The second revolution relaxd's lidar session assembles, configured with `mount`, from the
/// SITL's A1 (on the ground, motor on), bytes and all.
fn one_scan(sc: Scenario, mount: LidarMount) -> Scan {
    let mut sitl = Sitl::new(sc, 1, SitlOptions::default());
    let mut lidar = LidarSession::new(LidarOptions {
        mount,
        ..LidarOptions::default()
    });
    let mut now = Timestamp::ZERO;
    lidar.start(now);
    let mut scans = Vec::new();
    while now < Timestamp::from_secs_f64(10.0) && scans.len() < 2 {
        now += Duration::from_millis(2);
        sitl.advance_to(now);
        let out = sitl.lidar_poll_output();
        if !out.is_empty() {
            lidar.handle_bytes(now, &out);
        }
        if lidar.poll_timeout().is_some_and(|t| t <= now) {
            lidar.handle_timeout(now);
        }
        scans.extend(std::iter::from_fn(|| lidar.poll_scan()));
        while lidar.poll_event().is_some() {}
        while let Some(req) = lidar.poll_transmit() {
            sitl.lidar_receive(&req);
        }
        while let Some(on) = lidar.poll_motor() {
            sitl.lidar_set_motor(on);
        }
    }
    scans.pop().expect("two revolutions within 10 s")
}

/// The body-frame points of a scan's returns.
fn points(scan: &Scan) -> Vec<(f64, f64)> {
    scan.samples
        .iter()
        .filter(|s| s.is_valid())
        .map(|s| {
            let (a, r) = (s.angle_rad as f64, s.range_m as f64);
            (r * a.cos(), r * a.sin())
        })
        .collect()
}

/// The returns' mean point.
fn mean(p: &[(f64, f64)]) -> (f64, f64) {
    let n = p.len() as f64;
    let (x, y) = p.iter().fold((0.0, 0.0), |(a, b), q| (a + q.0, b + q.1));
    (x / n, y / n)
}

#[test]
fn a_mounted_a1_sees_the_pole_where_it_is_when_relaxd_knows_the_mount() {
    for mount in [
        LidarMount::default(),
        MOUNT,
        LidarMount {
            yaw_deg: 90.0,
            ..LidarMount::default()
        },
        LidarMount {
            upside_down: true,
            ..LidarMount::default()
        },
        LidarMount {
            x_m: 0.1,
            y_m: 0.05,
            ..LidarMount::default()
        },
    ] {
        // GIVEN the SITL's A1 mounted as relaxd is told
        let scan = one_scan(pole_scenario(mount), mount);
        let p = points(&scan);
        // THEN the only returns are the pole's near face, 3 m ahead and 1 m left of the centre
        // (its centre less about two thirds of its 0.1 m radius towards the vehicle)
        assert!(p.len() >= 2, "{mount:?}: {} returns", p.len());
        let (x, y) = mean(&p);
        let d = (x - 3.0).hypot(y - 1.0);
        assert!(
            (0.03..0.12).contains(&d),
            "{mount:?}: pole seen at ({x:.3}, {y:.3})"
        );
        for q in &p {
            assert!(
                (q.0 - 3.0).hypot(q.1 - 1.0) < 0.1 + 0.01,
                "{mount:?}: a return off the pole at {q:?}"
            );
        }
    }
}

#[test]
fn a_wrong_mount_puts_the_pole_elsewhere() {
    for told in [
        // Mirrored in the SITL, not in the config.
        LidarMount {
            upside_down: false,
            ..MOUNT
        },
        // No mount configured at all.
        LidarMount::default(),
    ] {
        // GIVEN the SITL's A1 turned, upside down and offset, and relaxd told otherwise
        let scan = one_scan(pole_scenario(MOUNT), told);
        let (x, y) = mean(&points(&scan));
        // THEN the pole is seen metres away from where it is
        assert!(
            (x - 3.0).hypot(y - 1.0) > 2.0,
            "{told:?}: pole seen at ({x:.3}, {y:.3})"
        );
    }
}

fn planner(sc: &Scenario, cfg: &Config) -> RoutePlanner {
    let image = relax::sim::survey::survey_map(sc, 0.1);
    let mut planning = cfg.planning.clone();
    planning.map_origin_in_local_m = [-sc.start.x, -sc.start.y];
    RoutePlanner::from_image(&image, &planning, Path::new("survey")).expect("survey map plans")
}

/// The farm, seed 2, with the SITL's A1 mounted as `sitl` and relaxd told `told`.
fn farm(sitl: LidarMount, told: LidarMount) -> (LockstepRun, String) {
    let mut sc = Scenario::builtin("farm").unwrap();
    sc.lidar.mount = sitl;
    let mut cfg = Config::default();
    cfg.lidar.mount = told;
    cfg.validate(Path::new("<test>")).expect("a valid mount");
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let planner = planner(&sc, &cfg);
    let run = run_mission(
        sc,
        2,
        cfg,
        policy,
        Some(planner),
        &LockstepOptions::default(),
    );
    let text = run
        .notes
        .iter()
        .map(|(t, n)| format!("{t:.1}s {n}"))
        .collect::<Vec<_>>()
        .join("\n");
    let r = &run.report;
    eprintln!(
        "farm seed 2, A1 {sitl:?}, relaxd told {told:?}: {:?} in {:.1} s, path {:.1} m, {} collision(s)",
        r.outcome,
        r.time_s,
        r.path_m,
        r.collisions.len()
    );
    (run, text)
}

#[test]
fn the_farm_is_flown_with_a_turned_upside_down_offset_a1() {
    // GIVEN the A1 turned 135°, upside down and 0.1 m forward, 0.05 m left, and relaxd told so
    let (run, text) = farm(MOUNT, MOUNT);
    // THEN the mission reaches the target through the unmapped bars without a collision
    assert_eq!(run.report.outcome, SimOutcome::Reached, "{text}");
    assert!(run.report.collisions.is_empty(), "{text}");
    assert!(run.report.landed, "{text}");
}

#[test]
fn a_mirrored_a1_configured_upright_does_not_fly_the_farm() {
    // GIVEN the same A1, and relaxd not told that it is upside down
    let told = LidarMount {
        upside_down: false,
        ..MOUNT
    };
    let (run, text) = farm(MOUNT, told);
    // THEN the flight does not succeed: it collides or makes no progress to the target
    let r = &run.report;
    assert!(
        r.outcome != SimOutcome::Reached || !r.collisions.is_empty(),
        "a wrong mount flew the farm cleanly:\n{text}"
    );
}
