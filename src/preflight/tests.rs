//! The judging of every item, OK and otherwise, from hand-made facts.

use super::*;
use crate::autopilot::Link;
use crate::autopilot::params::ParamCheckOptions;
use crate::msg::ScanSample;
use crate::time::Timestamp;

fn config_ok() -> ConfigFacts {
    ConfigFacts {
        source: "/etc/relaxd/relaxd.toml".into(),
        problems: Vec::new(),
        start: StartMode::Pilot,
        target: Some([25.0, 0.0]),
        localization: false,
    }
}

/// A scan with three returns in each direction, the nearest 1 m ahead, 2 m left, 3 m behind,
/// 4 m right, and a lone speckle 0.2 m ahead.
fn cross_scan() -> Scan {
    let sample = |deg: f64, r: f32| ScanSample {
        angle_rad: deg.to_radians() as f32,
        range_m: r,
        quality: 40,
        offset_us: 0,
    };
    let mut samples = vec![sample(3.0, 0.2), sample(300.0, 0.0)];
    for (deg, r) in [(0.0, 1.0), (90.0, 2.0), (180.0, 3.0), (270.0, 4.0)] {
        for d in [-30.0, 0.0, 30.0] {
            samples.push(sample((deg + d + 360.0) % 360.0, r));
        }
    }
    Scan {
        stamp: Timestamp::ZERO,
        samples,
    }
}

fn a1() -> DeviceInfo {
    DeviceInfo {
        model: 0x18,
        firmware: (1, 29),
        hardware: 7,
        serial: [0xAB; 16],
    }
}

fn revolutions(n: usize, period_s: f64, valid: usize) -> Vec<Revolution> {
    (0..n)
        .map(|i| Revolution {
            stamp_s: 1.0 + i as f64 * period_s,
            samples: 360,
            valid,
        })
        .collect()
}

fn lidar_ok() -> LidarFacts {
    LidarFacts {
        port: "/dev/rplidar".into(),
        baud: 115_200,
        open_error: None,
        answer_wait_s: 5.0,
        info: Some(a1()),
        health: Some(Health {
            status: HealthStatus::Good,
            error_code: 0,
        }),
        scan_started: true,
        revolutions: revolutions(11, 1.0 / 5.5, 120),
        window_s: 2.0,
        one_scan: Some(cross_scan()),
        problems: Vec::new(),
        driver_error: None,
        mount: LidarMount::default(),
        lidar_timeout_s: 1.0,
    }
}

/// A parameter check with PX4's answers (None: unanswered).
fn params(localization: bool, answers: &[(&str, Option<ParamValue>)]) -> ParamCheck {
    let mut link = Link::new(Default::default());
    let mut p = ParamCheck::new(ParamCheckOptions::default(), localization, 0.5);
    p.start(Timestamp::ZERO, &mut link);
    for (name, v) in answers {
        match v {
            Some(v) => p.on_value(name, *v),
            None => p.on_unanswered(name),
        }
    }
    p.give_up();
    p
}

fn good_params() -> ParamCheck {
    use ParamValue::{Float, Int};
    params(
        false,
        &[
            ("COM_OF_LOSS_T", Some(Float(1.0))),
            ("COM_OBL_RC_ACT", Some(Int(4))),
            ("MAV_1_CONFIG", Some(Int(102))),
            ("MAV_1_MODE", Some(Int(2))),
            ("MAV_1_FORWARD", Some(Int(0))),
        ],
    )
}

fn heard_ok() -> Heard {
    Heard {
        system_id: 1,
        component_id: 1,
        px4: true,
        after_s: 0.4,
        mode: Some(FlightMode::Hold),
        armed: false,
        landed: LandedState::OnGround,
        version: Some(Version {
            flight_sw: 0x0110_00FF,
            custom: *b"relaxsim",
        }),
        version_request: Some(CommandOutcome::Accepted),
        params: good_params(),
        local_position: true,
        attitude: true,
        global: GlobalFacts {
            gps: Some((3, 12)),
            home: true,
            origin: true,
            global_position: true,
        },
        health: String::new(),
        listened_s: 1.2,
    }
}

fn autopilot_ok() -> AutopilotFacts {
    AutopilotFacts {
        connection: "serial:/dev/serial0:921600".into(),
        open_error: None,
        heartbeat_wait_s: 5.0,
        io_error: None,
        localization: false,
        heard: Some(heard_ok()),
    }
}

fn facts_ok() -> Facts {
    Facts {
        config: config_ok(),
        lidar: Gathered::Facts(lidar_ok()),
        autopilot: Gathered::Facts(autopilot_ok()),
        map: Gathered::Facts(MapFacts::Loaded {
            path: "/var/lib/relaxd/maps/site.yaml".into(),
            width: 400,
            height: 300,
            resolution_m: 0.05,
            planner: "theta-star".into(),
            localizer: None,
        }),
        model: Gathered::Facts(ModelFacts::Baseline),
    }
}

/// The one line of `item`.
fn line<'a>(lines: &'a [Line], item: &str) -> &'a Line {
    let found: Vec<&Line> = lines.iter().filter(|l| l.item == item).collect();
    assert_eq!(found.len(), 1, "{item} in {lines:#?}");
    found[0]
}

fn level_of(lines: &[Line], item: &str) -> Level {
    line(lines, item).level
}

#[test]
fn everything_ready_is_all_ok_and_a_flight_could_start() {
    let r = judge(&facts_ok());
    let items: Vec<&str> = r.lines.iter().map(|l| l.item.as_str()).collect();
    assert_eq!(
        items,
        [
            "config",
            "lidar",
            "lidar health",
            "lidar scan rate",
            "lidar returns",
            "lidar mount",
            "autopilot",
            "autopilot version",
            "param COM_OF_LOSS_T",
            "param COM_OBL_RC_ACT",
            "param MAV_1_CONFIG",
            "param MAV_1_MODE",
            "param MAV_1_FORWARD",
            "local position",
            "attitude",
            "global position",
            "armed",
            "px4 health",
            "map",
            "model",
        ]
    );
    for l in &r.lines {
        assert_eq!(l.level, Level::Ok, "{l}");
    }
    assert!(r.flight_could_start());
    assert_eq!(r.count(Level::Ok), r.lines.len());
    let text: Vec<String> = r.lines.iter().map(|l| l.to_string()).collect();
    assert_eq!(
        text[0],
        "OK   config: /etc/relaxd/relaxd.toml: valid; target (25.0, 0.0), mission.start = pilot"
    );
    assert!(text[1].starts_with("OK   lidar: RPLIDAR A1 (model 0x18) firmware 1.29"));
    assert!(text[1].ends_with("on /dev/rplidar"), "{}", text[1]);
    assert_eq!(
        text[3],
        "OK   lidar scan rate: 5.5 Hz over 2.0 s (11 revolutions)"
    );
    assert_eq!(
        text[4],
        "OK   lidar returns: 120 valid of 360 samples per revolution (min 120, max 120, 11 revolutions)"
    );
    assert!(
        text[6]
            .starts_with("OK   autopilot: PX4, system 1 component 1 on serial:/dev/serial0:921600")
    );
    assert_eq!(
        text[7],
        "OK   autopilot version: PX4 v1.16.0 (release), custom version relaxsim"
    );
    assert_eq!(text[8], "OK   param COM_OF_LOSS_T: 1 s");
    assert_eq!(
        text[15],
        "OK   global position: GPS 3D fix (12 satellites), home set, EKF origin set, GLOBAL_POSITION_INT"
    );
    assert_eq!(text[16], "OK   armed: disarmed, on the ground");
    assert!(text[18].starts_with("OK   map: /var/lib/relaxd/maps/site.yaml: 400 x 300 cells of 0.05 m (20.0 x 15.0 m), planner theta-star"));
}

#[test]
fn line_format_pads_the_tag() {
    assert_eq!(Line::ok("a", "b").to_string(), "OK   a: b");
    assert_eq!(Line::warn("a", "b").to_string(), "WARN a: b");
    assert_eq!(Line::fail("a", "b").to_string(), "FAIL a: b");
    let mut r = Report {
        lines: vec![Line::ok("a", "b"), Line::warn("c", "d")],
    };
    assert!(r.flight_could_start(), "warnings do not stop a flight");
    r.lines.push(Line::fail("e", "f"));
    assert!(!r.flight_could_start());
}

#[test]
fn config_problems_fail_one_line_each() {
    let mut c = config_ok();
    c.problems = vec![
        "mission.altitude_m must be within 0.5..=50 m, got 100".into(),
        "lidar.baud must be > 0".into(),
    ];
    let lines = judge_config(&c);
    assert_eq!(lines.len(), 2);
    assert!(
        lines
            .iter()
            .all(|l| l.level == Level::Fail && l.item == "config")
    );
    assert_eq!(
        lines[0].detail,
        "/etc/relaxd/relaxd.toml: mission.altitude_m must be within 0.5..=50 m, got 100"
    );
    // No target: a passenger, which is fine.
    c.problems.clear();
    c.target = None;
    c.localization = true;
    let l = &judge_config(&c)[0];
    assert_eq!(l.level, Level::Ok);
    assert!(
        l.detail.contains("passenger") && l.detail.contains("localization mode"),
        "{l}"
    );
}

#[test]
fn a_part_not_checked_fails() {
    let mut f = facts_ok();
    f.lidar = Gathered::NotChecked("[lidar] is invalid (see the config lines)".into());
    f.autopilot = Gathered::NotChecked("[autopilot] is invalid".into());
    f.map = Gathered::NotChecked("[planning] is invalid".into());
    f.model = Gathered::NotChecked("[policy] is invalid".into());
    let r = judge(&f);
    for item in ["lidar", "autopilot", "map", "model"] {
        let l = line(&r.lines, item);
        assert_eq!(l.level, Level::Fail, "{l}");
        assert!(l.detail.starts_with("not checked: ["), "{l}");
    }
    assert!(!r.flight_could_start());
}

#[test]
fn a_lidar_port_that_does_not_open_fails_naming_it() {
    let mut l = lidar_ok();
    l.open_error =
        Some("cannot open lidar serial port /dev/ttyUSB9: No such file or directory".into());
    let lines = judge_lidar(&l);
    assert_eq!(lines.len(), 1);
    assert_eq!(lines[0].level, Level::Fail);
    assert!(lines[0].detail.contains("/dev/ttyUSB9"), "{}", lines[0]);
    assert!(lines[0].detail.contains("--serial"), "{}", lines[0]);
}

#[test]
fn a_silent_lidar_fails_naming_port_and_baud() {
    let mut l = lidar_ok();
    l.info = None;
    l.health = None;
    l.scan_started = false;
    l.revolutions.clear();
    l.one_scan = None;
    l.problems = vec!["no reply to GET_HEALTH".into()];
    let lines = judge_lidar(&l);
    assert_eq!(lines.len(), 1);
    let d = &lines[0].detail;
    assert_eq!(lines[0].level, Level::Fail);
    assert!(
        d.starts_with(
            "no answer from /dev/rplidar at 115200 baud within 5 s (last: no reply to GET_HEALTH)"
        ),
        "{d}"
    );
}

#[test]
fn lidar_device_and_health_verdicts() {
    // Not an A1: a warning.
    let mut l = lidar_ok();
    l.info = Some(DeviceInfo {
        model: 0x28,
        ..a1()
    });
    assert_eq!(level_of(&judge_lidar(&l), "lidar"), Level::Warn);
    // No GET_INFO answer but health and scans: a failure.
    l.info = None;
    assert_eq!(level_of(&judge_lidar(&l), "lidar"), Level::Fail);
    let mut l = lidar_ok();
    for (status, level) in [
        (HealthStatus::Good, Level::Ok),
        (HealthStatus::Warning, Level::Warn),
        (HealthStatus::Error, Level::Fail),
    ] {
        l.health = Some(Health {
            status,
            error_code: 0x8001,
        });
        let lines = judge_lidar(&l);
        let h = line(&lines, "lidar health");
        assert_eq!(h.level, level, "{h}");
        if level != Level::Ok {
            assert!(h.detail.contains("0x8001"), "{h}");
        }
    }
    l.health = None;
    assert_eq!(level_of(&judge_lidar(&l), "lidar health"), Level::Fail);
}

#[test]
fn lidar_scan_rate_verdicts() {
    let rate = |l: &LidarFacts| line(&judge_lidar(l), "lidar scan rate").clone();
    // Never started scanning.
    let mut l = lidar_ok();
    l.scan_started = false;
    l.revolutions.clear();
    let r = rate(&l);
    assert_eq!(r.level, Level::Fail);
    assert!(r.detail.contains("never started scanning"), "{r}");
    // Started, but at most one revolution: the motor.
    for n in [0, 1] {
        let mut l = lidar_ok();
        l.revolutions.truncate(n);
        let r = rate(&l);
        assert_eq!(r.level, Level::Fail, "{r}");
        assert!(r.detail.starts_with(&format!("{n} revolution(s)")), "{r}");
        assert!(r.detail.contains("motor"), "{r}");
    }
    // Slower than the mission's lidar timeout: relaxd would see the lidar as lost.
    let mut l = lidar_ok();
    l.revolutions = revolutions(3, 1.5, 100);
    let r = rate(&l);
    assert_eq!(r.level, Level::Fail, "{r}");
    assert!(r.detail.contains("mission.lidar_timeout_s"), "{r}");
    // Slow but within the timeout, or fast: a warning.
    for period in [0.4, 0.05] {
        l.revolutions = revolutions(6, period, 100);
        let r = rate(&l);
        assert_eq!(r.level, Level::Warn, "{r}");
        assert!(r.detail.contains("outside the A1's usual"), "{r}");
    }
    // Restarts while measuring: a warning with the reason.
    let mut l = lidar_ok();
    l.problems = vec!["scan stalled".into()];
    let r = rate(&l);
    assert_eq!(r.level, Level::Warn, "{r}");
    assert!(
        r.detail.contains("restarted 1 time(s), last: scan stalled"),
        "{r}"
    );
}

#[test]
fn lidar_returns_verdicts() {
    let mut l = lidar_ok();
    l.revolutions = revolutions(5, 0.18, 0);
    let r = line(&judge_lidar(&l), "lidar returns").clone();
    assert_eq!(r.level, Level::Warn, "{r}");
    assert!(r.detail.contains("window is covered"), "{r}");
    // Without revolutions there is no returns line (the scan rate line fails instead).
    l.revolutions.clear();
    assert!(judge_lidar(&l).iter().all(|x| x.item != "lidar returns"));
}

#[test]
fn the_mount_is_named_and_applied_to_one_scan() {
    let l = lidar_ok();
    let m = line(&judge_lidar(&l), "lidar mount").clone();
    assert_eq!(m.level, Level::Ok);
    assert!(
        m.detail.starts_with("upright, the A1's 0° on the nose"),
        "{m}"
    );
    assert!(m.detail.contains("(the default)"), "{m}");
    assert!(
        m.detail
            .contains("nearest ahead 1.00 m, left 2.00 m, behind 3.00 m, right 4.00 m"),
        "{m}"
    );
    let turned = LidarMount {
        yaw_deg: -90.0,
        upside_down: true,
        x_m: 0.1,
        y_m: 0.0,
    };
    let d = describe_mount(&turned);
    assert_eq!(
        d,
        "upside down, the A1's 0° at -90.0° counter-clockwise of the nose, centre 0.10 m forward and 0.00 m left of the reference point"
    );
    let mut l = lidar_ok();
    l.one_scan = None;
    let m = line(&judge_lidar(&l), "lidar mount").clone();
    assert!(m.detail.ends_with("no scan to apply it to"), "{m}");
    // Quarters: each 90° wide, centred on its direction; the third closest return counts
    // (the speckle at 0.2 m does not), and a quarter with fewer than three has none.
    let mut s = cross_scan();
    s.samples.retain(|x| x.angle_rad < 1.0 || x.angle_rad > 5.5);
    assert_eq!(nearest_by_quarter(&s), [Some(1.0), None, None, None]);
    s.samples.retain(|x| x.angle_rad < 0.1);
    assert_eq!(s.samples.len(), 2, "the speckle and one return at 1 m");
    assert_eq!(nearest_by_quarter(&s), [None; 4]);
}

#[test]
fn a_transport_that_does_not_open_or_a_silent_link_fails_naming_it() {
    let mut a = autopilot_ok();
    a.open_error =
        Some("cannot bind UDP 127.0.0.1:14540 for udpin:127.0.0.1:14540: Address in use".into());
    let lines = judge_autopilot(&a);
    assert_eq!(lines.len(), 1);
    assert_eq!(lines[0].level, Level::Fail);
    assert!(
        lines[0].detail.contains("udpin:127.0.0.1:14540"),
        "{}",
        lines[0]
    );
    let mut a = autopilot_ok();
    a.connection = "udpin:0.0.0.0:14599".into();
    a.heard = None;
    let lines = judge_autopilot(&a);
    assert_eq!(lines.len(), 1);
    assert_eq!(lines[0].level, Level::Fail);
    assert!(
        lines[0]
            .detail
            .starts_with("no heartbeat on udpin:0.0.0.0:14599 within 5 s"),
        "{}",
        lines[0]
    );
}

#[test]
fn autopilot_identity_version_and_link_verdicts() {
    let mut a = autopilot_ok();
    let h = a.heard.as_mut().unwrap();
    h.px4 = false;
    h.version = None;
    h.version_request = Some(CommandOutcome::Unsupported);
    let lines = judge_autopilot(&a);
    assert_eq!(level_of(&lines, "autopilot"), Level::Warn);
    let v = line(&lines, "autopilot version");
    assert_eq!(v.level, Level::Warn);
    assert!(v.detail.contains("REQUEST_MESSAGE Unsupported"), "{v}");
    // An older PX4.
    let mut a = autopilot_ok();
    a.heard.as_mut().unwrap().version = Some(Version {
        flight_sw: 0x010E_03FF,
        custom: [0xde, 0xad, 0xbe, 0xef, 0, 0, 0, 1],
    });
    let lines = judge_autopilot(&a);
    let v = line(&lines, "autopilot version");
    assert_eq!(v.level, Level::Warn);
    assert!(
        v.detail
            .contains("v1.14.3 (release), custom version deadbeef00000001"),
        "{v}"
    );
    // The link failing while listening.
    let mut a = autopilot_ok();
    a.io_error = Some("receive: Connection refused".into());
    let lines = judge_autopilot(&a);
    assert!(
        lines
            .iter()
            .any(|l| l.level == Level::Fail && l.detail.contains("Connection refused"))
    );
}

#[test]
fn parameters_keep_the_parameter_checks_verdicts() {
    use ParamValue::{Float, Int};
    let mut a = autopilot_ok();
    a.heard.as_mut().unwrap().params = params(
        false,
        &[
            ("COM_OF_LOSS_T", Some(Float(10.0))),
            ("COM_OBL_RC_ACT", Some(Int(0))),
            ("MAV_1_CONFIG", None),
            ("MAV_1_MODE", Some(Int(2))),
            ("MAV_1_FORWARD", Some(Int(0))),
        ],
    );
    let lines = judge_autopilot(&a);
    let loss = line(&lines, "param COM_OF_LOSS_T");
    assert_eq!(loss.level, Level::Fail);
    assert!(loss.detail.starts_with("COM_OF_LOSS_T is 10.0 s"), "{loss}");
    assert!(
        loss.detail.ends_with("(relaxd would not take control)"),
        "{loss}"
    );
    assert_eq!(level_of(&lines, "param COM_OBL_RC_ACT"), Level::Warn);
    assert_eq!(level_of(&lines, "param MAV_1_CONFIG"), Level::Warn);
    assert_eq!(level_of(&lines, "param MAV_1_MODE"), Level::Ok);
    // A required parameter PX4 never answered.
    a.heard.as_mut().unwrap().params = params(false, &[]);
    let lines = judge_autopilot(&a);
    let l = line(&lines, "param COM_OBL_RC_ACT");
    assert_eq!(l.level, Level::Fail);
    assert!(l.detail.contains("could not be read"), "{l}");
    // Localization: PX4 must fuse relax's ODOMETRY.
    a.heard.as_mut().unwrap().params = params(
        true,
        &[
            ("COM_OF_LOSS_T", Some(Float(1.0))),
            ("COM_OBL_RC_ACT", Some(Int(4))),
            ("EKF2_EV_CTRL", Some(Int(0))),
            ("EKF2_GPS_CTRL", Some(Int(0))),
        ],
    );
    let lines = judge_autopilot(&a);
    assert_eq!(level_of(&lines, POSITION_SOURCE), Level::Fail);
    a.heard.as_mut().unwrap().params = params(
        true,
        &[
            ("EKF2_EV_CTRL", Some(Int(9))),
            ("EKF2_GPS_CTRL", Some(Int(0))),
        ],
    );
    assert_eq!(level_of(&judge_autopilot(&a), POSITION_SOURCE), Level::Ok);
    // The check switched off: one warning.
    let mut off = ParamCheck::new(
        ParamCheckOptions {
            enabled: false,
            ..Default::default()
        },
        false,
        0.5,
    );
    off.give_up();
    a.heard.as_mut().unwrap().params = off;
    let lines = judge_autopilot(&a);
    assert_eq!(level_of(&lines, "params"), Level::Warn);
    assert!(lines.iter().all(|l| !l.item.starts_with("param ")));
}

#[test]
fn position_verdicts() {
    // No local position: relaxd would wait for ever.
    let mut a = autopilot_ok();
    a.heard.as_mut().unwrap().local_position = false;
    let l = line(&judge_autopilot(&a), "local position").clone();
    assert_eq!(l.level, Level::Fail, "{l}");
    assert!(l.detail.contains("no LOCAL_POSITION_NED"), "{l}");
    // In localization mode it comes from relaxd itself.
    a.localization = true;
    assert_eq!(level_of(&judge_autopilot(&a), "local position"), Level::Ok);
    // No attitude.
    let mut a = autopilot_ok();
    a.heard.as_mut().unwrap().attitude = false;
    assert_eq!(level_of(&judge_autopilot(&a), "attitude"), Level::Fail);
    // No global position: a warning with GPS, fine without.
    let mut a = autopilot_ok();
    a.heard.as_mut().unwrap().global = GlobalFacts {
        gps: Some((1, 3)),
        ..Default::default()
    };
    let g = line(&judge_autopilot(&a), "global position").clone();
    assert_eq!(g.level, Level::Warn, "{g}");
    assert!(g.detail.contains("(GPS no fix (3 satellites))"), "{g}");
    a.localization = true;
    let g = line(&judge_autopilot(&a), "global position").clone();
    assert_eq!(g.level, Level::Ok, "{g}");
    assert!(g.detail.contains("not needed"), "{g}");
    // Home alone is a global position.
    let mut a = autopilot_ok();
    a.heard.as_mut().unwrap().global = GlobalFacts {
        home: true,
        ..Default::default()
    };
    assert_eq!(level_of(&judge_autopilot(&a), "global position"), Level::Ok);
}

#[test]
fn an_armed_vehicle_and_px4_health_are_warnings() {
    let mut a = autopilot_ok();
    let h = a.heard.as_mut().unwrap();
    h.armed = true;
    h.landed = LandedState::InAir;
    h.health = "Preflight Fail: Compass Sensor 0 missing".into();
    let lines = judge_autopilot(&a);
    let armed = line(&lines, "armed");
    assert_eq!(armed.level, Level::Warn);
    assert!(
        armed.detail.starts_with("ARMED (in the air, mode Hold)"),
        "{armed}"
    );
    assert!(armed.detail.contains("commanded nothing"), "{armed}");
    let health = line(&lines, "px4 health");
    assert_eq!(health.level, Level::Warn);
    assert!(
        health.detail.contains("Compass Sensor 0 missing"),
        "{health}"
    );
}

#[test]
fn map_verdicts() {
    assert_eq!(
        judge_map(&MapFacts::NotConfigured {
            localization: false
        })
        .level,
        Level::Ok
    );
    let l = judge_map(&MapFacts::NotConfigured { localization: true });
    assert_eq!(l.level, Level::Fail);
    assert!(l.detail.contains("--map"), "{l}");
    let l = judge_map(&MapFacts::Failed(
        "survey map: /tmp/x.yaml: cannot read: No such file or directory".into(),
    ));
    assert_eq!(l.level, Level::Fail);
    assert!(l.detail.starts_with("survey map: /tmp/x.yaml"), "{l}");
    let loaded = |localizer| MapFacts::Loaded {
        path: "/m/a.yaml".into(),
        width: 10,
        height: 20,
        resolution_m: 0.1,
        planner: "astar".into(),
        localizer,
    };
    let l = judge_map(&loaded(Some(Ok(()))));
    assert_eq!(l.level, Level::Ok);
    assert!(l.detail.ends_with("planner astar, localizer ready"), "{l}");
    let l = judge_map(&loaded(Some(Err("map has no occupied cells".into()))));
    assert_eq!(l.level, Level::Fail);
    assert!(
        l.detail
            .starts_with("/m/a.yaml: localization map: map has no occupied cells"),
        "{l}"
    );
}

#[test]
fn model_verdicts() {
    assert_eq!(judge_model(&ModelFacts::Baseline).level, Level::Ok);
    let l = judge_model(&ModelFacts::Loaded {
        file: "builtin:d3qn".into(),
        engine: "dense".into(),
    });
    assert_eq!(l.to_string(), "OK   model: builtin:d3qn, engine dense");
    let l = judge_model(&ModelFacts::Failed(
        "/var/lib/relaxd/m.onnx: reading the model: No such file or directory".into(),
    ));
    assert_eq!(l.level, Level::Fail);
    assert!(l.detail.starts_with("/var/lib/relaxd/m.onnx"), "{l}");
}

#[test]
fn any_failed_item_stops_a_flight() {
    let mut f = facts_ok();
    f.model = Gathered::Facts(ModelFacts::Failed("m.onnx: bad".into()));
    let r = judge(&f);
    assert!(!r.flight_could_start());
    assert_eq!(r.count(Level::Fail), 1);
}
