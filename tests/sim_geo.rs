//! Maps that survive a reboot: a survey map records where it is on Earth (PX4's global origin
//! at the survey), and a mission on a later boot, whose local origin is elsewhere, places the
//! map and its target by that. Without GPS, relax tells PX4 the map's place instead.

#[allow(dead_code)] // each test file uses its own part of the shared set-up
mod common;

use common::Notes;
use relax::flight::Flight;
use relax::frames::{Geodetic, enu_to_geodetic};
use relax::mapping::map_file::{load_map_geo, save_map_geo};
use relax::mission::TargetFrame;
use relax::route::{MapPlacement, RoutePlanner};
use relax::sim::lockstep::{LockstepOptions, LockstepRun, run_mission};
use relax::sim::px4::Px4Sim;
use relax::sim::report::SimOutcome;
use relax::sim::survey::{arena_localization, arena_survey, gps_denied, survey_map};
use std::path::PathBuf;

/// The stand-in's origin on the survey day (PX4 SITL's default home).
fn survey_origin() -> Geodetic {
    let p = Px4Sim::default();
    Geodetic {
        lat_deg: p.origin_lat_deg,
        lon_deg: p.origin_lon_deg,
        alt_m: p.origin_alt_m,
    }
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("relax-geo-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir is writable");
    dir
}

/// The arena surveyed from its centre; the map saved as relaxd saves it.
fn surveyed_map(dir: &std::path::Path) -> PathBuf {
    let (sc, mut cfg, opts) = arena_survey();
    // relaxd's own cell size: the map a mission plans on.
    cfg.mapping.slam.resolution_m = relax::config::Config::default().mapping.slam.resolution_m;
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    let run = run_mission(sc, 1, cfg, policy, None, &opts);
    let map = run.saved_map.expect("mapping mode saves a map");
    let geo = run
        .saved_map_geo
        .expect("PX4 had a global origin at the survey");
    let o = survey_origin();
    assert!(
        (geo.origin.lat_deg - o.lat_deg).abs() < 1e-7
            && (geo.origin.lon_deg - o.lon_deg).abs() < 1e-7
            && (geo.origin.alt_m - o.alt_m).abs() < 1e-3
            && geo.heading_deg == 0.0,
        "{geo:?}"
    );
    let yaml = dir.join("arena.yaml");
    save_map_geo(&yaml, &map, Some(&geo)).expect("map saved");
    assert_eq!(load_map_geo(&yaml).expect("map read back").1, Some(geo));
    yaml
}

/// Another day: the vehicle is powered up at `start` (world metres; the survey's local origin
/// was the world's (0, 0)), so PX4's local origin and global origin are there. The target is
/// the arena's, given on the map.
fn mission_on(map: &std::path::Path, start: [f64; 2], placement: MapPlacement) -> LockstepRun {
    let (mut sc, _, _) = arena_survey();
    sc.start.x = start[0];
    sc.start.y = start[1];
    // On the surveyed circuit (a survey map has unknown holes off it).
    sc.target.x = 14.0;
    sc.target.y = 12.0;
    sc.time_limit_s = 150.0;
    let mut cfg = relax::config::Config::default();
    cfg.planning.map = Some(map.to_path_buf());
    cfg.planning.placement = placement;
    cfg.mission.target_frame = TargetFrame::Map;
    cfg.mission.target_m = Some([14.0, 12.0]);
    assert!(cfg.problems().is_empty(), "{:?}", cfg.problems());
    let planner = RoutePlanner::load(&cfg.planning).expect("the map loads");
    let mut px4_sim = Px4Sim::default();
    let moved = enu_to_geodetic(
        &survey_origin(),
        nalgebra::Vector3::new(start[0], start[1], 0.0),
    );
    px4_sim.origin_lat_deg = moved.lat_deg;
    px4_sim.origin_lon_deg = moved.lon_deg;
    let opts = LockstepOptions {
        px4_sim,
        ..Default::default()
    };
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    run_mission(sc, 1, cfg, policy, planner, &opts)
}

#[test]
fn a_survey_map_is_placed_by_its_geodetic_origin_after_a_reboot_elsewhere() {
    let dir = scratch("reboot");
    let map = surveyed_map(&dir);
    // Powered up 14 m west and 14 m south of the survey's take-off point (20 m away).
    let start = [-14.0, -14.0];
    let run = mission_on(&map, start, MapPlacement::Auto);
    let notes = Notes::of(&run);
    assert_eq!(
        run.report.outcome,
        SimOutcome::Reached,
        "{} {notes:?}",
        run.report.summary()
    );
    assert!(run.report.collisions.is_empty(), "{}", run.report.summary());
    // The map's (0, 0) is the survey's take-off point: 14 m east and north of today's origin,
    // to within PX4's 1e-7 degree origin (about a centimetre).
    let placed = notes.containing("map placed by its geodetic origin");
    assert_eq!(placed.len(), 1, "{notes:?}");
    assert!(
        placed[0].contains("14.00 m east, 14.00 m north")
            || placed[0].contains("13.99 m")
            || placed[0].contains("14.01 m"),
        "{placed:?}"
    );
    assert!(
        notes.any("target (14.00, 12.00) on the map is (28.00, 26.00)"),
        "{notes:?}"
    );

    // The same map placed by the configured offset (0, 0), as before geo-referencing: the
    // mission flies to the wrong place, 20 m off.
    let run = mission_on(&map, start, MapPlacement::Offset);
    assert_ne!(
        run.report.outcome,
        SimOutcome::Reached,
        "{}",
        run.report.summary()
    );
    assert!(!Notes::of(&run).any("map placed by its geodetic origin"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_geo_map_waits_for_px4s_origin_and_refuses_without_one() {
    use mavlink::MavHeader;
    use mavlink::dialects::common::*;
    use relax::time::Timestamp;
    let dir = scratch("no-origin");
    let sc = arena_survey().0;
    let map = survey_map(&sc, 0.1);
    let yaml = dir.join("site.yaml");
    let geo = relax::mapping::MapGeo {
        origin: survey_origin(),
        heading_deg: 0.0,
    };
    save_map_geo(&yaml, &map, Some(&geo)).unwrap();
    let mut cfg = relax::config::Config::default();
    cfg.planning.map = Some(yaml.clone());
    cfg.mission.target_m = Some([14.0, 10.0]);
    cfg.autopilot.params.enabled = false;
    let planner = RoutePlanner::load(&cfg.planning).unwrap();
    assert!(planner.as_ref().is_some_and(|p| p.wants_global_origin()));
    // A PX4 with a local position and no global origin (a vehicle on its own vision or
    // flow, no GPS), heard by the flight core alone: it never answers GPS_GLOBAL_ORIGIN.
    let policy = Flight::policy_from_config(&cfg).unwrap();
    let mut flight = Flight::new(&cfg, policy, planner).unwrap();
    let px4 = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 0,
    };
    let mut asked = 0;
    let mut out = Vec::new();
    let mut deframer = relax::autopilot::Deframer::default();
    for k in 0..400u64 {
        let now = Timestamp::from_secs_f64(k as f64 * 0.05);
        if k % 20 == 0 {
            let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0x0003_0000, // Position
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                system_status: MavState::MAV_STATE_STANDBY,
                mavlink_version: 3,
            });
            flight.handle_mavlink(now, px4, &hb);
        }
        let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA::default());
        flight.handle_mavlink(now, px4, &pos);
        let att = MavMessage::ATTITUDE(ATTITUDE_DATA::default());
        flight.handle_mavlink(now, px4, &att);
        if k % 3 == 0 {
            let scan = relax::msg::Scan {
                stamp: now,
                samples: Vec::new(),
            };
            flight.handle_scan(now, &scan);
        }
        flight.handle_timeout(now);
        out.clear();
        while flight.poll_transmit(&mut out) {}
        deframer.push(&out);
        while let Some(frame) = deframer.next() {
            if let Ok((_, MavMessage::COMMAND_LONG(c))) = frame
                && c.command == MavCmd::MAV_CMD_REQUEST_MESSAGE
                && c.param1 == 49.0
            {
                asked += 1;
            }
        }
        assert!(!flight.link().vehicle().armed);
        if flight.outcome().is_some() {
            break;
        }
    }
    let out = format!("{:?}", flight.outcome());
    assert!(
        out.contains("PX4 reported no global origin in 10 s"),
        "{out}"
    );
    assert!(asked >= 4, "GPS_GLOBAL_ORIGIN asked for {asked} times");

    // A rotated map, or placement "geo" for a map without a place, is refused at load.
    let rotated = relax::mapping::MapGeo {
        heading_deg: 30.0,
        ..geo
    };
    save_map_geo(&yaml, &map, Some(&rotated)).unwrap();
    let e = RoutePlanner::load(&cfg.planning).unwrap_err().to_string();
    assert!(
        e.contains("site.yaml") && e.contains("geo_heading 30"),
        "{e}"
    );
    relax::mapping::save_map(&yaml, &map).unwrap();
    cfg.planning.placement = MapPlacement::Geo;
    let e = RoutePlanner::load(&cfg.planning).unwrap_err().to_string();
    assert!(
        e.contains("site.yaml") && e.contains("no geo_origin"),
        "{e}"
    );
    // A map-frame target needs a map; "geo" placement contradicts localization.
    let mut bad = relax::config::Config::default();
    bad.mission.target_frame = TargetFrame::Map;
    bad.planning.placement = MapPlacement::Geo;
    bad.localization.enabled = true;
    let p = bad.problems().join("\n");
    assert!(
        p.contains("mission.target_frame") && p.contains("planning.placement"),
        "{p}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn without_gps_relax_gives_px4_the_maps_origin() {
    // The GPS-denied localization flight, on a geo-referenced map: PX4 has no origin of its
    // own, relax sets it from the map, and PX4 then has a global position (it answers
    // GPS_GLOBAL_ORIGIN only with one).
    let (mut sc, cfg, opts) = arena_localization(gps_denied());
    sc.time_limit_s = 60.0;
    let mut cfg = cfg;
    cfg.mission.waypoints_m.clear();
    let map = opts.localization_map.clone().expect("a localization map");
    let geo = relax::mapping::MapGeo {
        origin: Geodetic {
            lat_deg: 52.5,
            lon_deg: 13.4,
            alt_m: 40.0,
        },
        heading_deg: 0.0,
    };
    let planner = RoutePlanner::from_image(&map, &cfg.planning, std::path::Path::new("<arena>"))
        .unwrap()
        .with_geo(Some(geo), std::path::Path::new("<arena>"))
        .unwrap();
    let policy = Flight::policy_from_config(&cfg).unwrap();
    let run = run_mission(sc, 1, cfg.clone(), policy, Some(planner), &opts);
    let notes = Notes::of(&run);
    assert_eq!(
        run.report.outcome,
        SimOutcome::Reached,
        "{} {notes:?}",
        run.report.summary()
    );
    // PX4's local origin is the map point -map_origin_in_local: that point on Earth.
    let o = cfg.planning.map_origin_in_local_m;
    let expect = enu_to_geodetic(&geo.origin, nalgebra::Vector3::new(-o[0], -o[1], 0.0));
    let set = notes.containing("set it from the map");
    assert_eq!(set.len(), 1, "{notes:?}");
    assert!(
        set[0].contains(&format!("{:.7}, {:.7}", expect.lat_deg, expect.lon_deg)),
        "{set:?} vs {expect:?}"
    );
    assert!(
        notes.any(&format!("PX4's global origin: {:.5}", expect.lat_deg)),
        "{notes:?}"
    );
}
