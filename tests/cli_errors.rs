//! Bad input at the binaries' edges: clear errors that name the thing, never a panic.

use std::process::Command;

fn relaxd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_relaxd"))
}

fn relax() -> Command {
    Command::new(env!("CARGO_BIN_EXE_relax"))
}

fn run(cmd: &mut Command) -> (i32, String) {
    let out = cmd.output().expect("binary runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!text.contains("panicked"), "panic: {text}");
    (out.status.code().unwrap_or(-1), text)
}

#[test]
fn missing_serial_port_is_named() {
    let (code, text) = run(relaxd().args([
        "--serial",
        "/dev/does-not-exist-relax",
        "--mavlink",
        "udpin:127.0.0.1:0",
        "--log",
        "text",
    ]));
    assert_ne!(code, 0);
    assert!(text.contains("/dev/does-not-exist-relax"), "{text}");
}

#[test]
fn no_heartbeat_names_the_connection() {
    // A pseudo-terminal stands in for the lidar so start-up gets as far as the autopilot.
    let pty = nix::pty::openpty(None, None).expect("pty");
    let path = nix::unistd::ttyname(&pty.slave).expect("pty name");
    let dir = std::env::temp_dir().join(format!("relax-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("hb.toml");
    std::fs::write(&cfg, "[autopilot]\nheartbeat_wait_s = 0.5\n").unwrap();
    let (code, text) = run(relaxd()
        .arg("--config")
        .arg(&cfg)
        .arg("--serial")
        .arg(&path)
        .args(["--mavlink", "udpin:127.0.0.1:0", "--log", "text"]));
    assert_ne!(code, 0);
    assert!(text.contains("no heartbeat"), "{text}");
    assert!(text.contains("udpin:127.0.0.1:0"), "{text}");
}

#[test]
fn malformed_config_names_file_line_and_key() {
    let dir = std::env::temp_dir().join(format!("relax-cli-cfg-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[mission]\naltitude_m = 3.0\nspeed = 4\n").unwrap();
    let (code, text) = run(relaxd().arg("--config").arg(&cfg));
    assert_ne!(code, 0);
    assert!(text.contains("bad.toml:3"), "{text}");
    assert!(text.contains("speed"), "{text}");
}

#[test]
fn check_names_each_failed_item_and_exits_1() {
    let dir = std::env::temp_dir().join(format!("relax-cli-check-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("check.toml");
    std::fs::write(&cfg, "[mission]\naltitude_m = 100.0\n").unwrap();
    let out = relaxd()
        .arg("check")
        .arg("--config")
        .arg(&cfg)
        .args([
            "--serial",
            "/dev/does-not-exist-relax",
            "--mavlink",
            "udpin:127.0.0.1:0",
            "--map",
            "/nonexistent/site.yaml",
            "--wait",
            "0.5",
            "--log",
            "text",
        ])
        .output()
        .expect("relaxd runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    let lines: Vec<&str> = stdout.lines().collect();
    let failed = |item: &str, names: &str| {
        assert!(
            lines
                .iter()
                .any(|l| l.starts_with(&format!("FAIL {item}: ")) && l.contains(names)),
            "FAIL {item} naming {names} in {stdout}"
        )
    };
    failed("config", "mission.altitude_m");
    failed("lidar", "/dev/does-not-exist-relax");
    failed("autopilot", "udpin:127.0.0.1:0");
    failed("map", "/nonexistent/site.yaml");
    assert!(
        lines.contains(&"OK   model: none needed (policy.kind = \"baseline\": the reactive rule)")
    );
    for l in &lines {
        assert!(
            l.starts_with("OK   ") || l.starts_with("WARN ") || l.starts_with("FAIL "),
            "{l}"
        );
    }
}

#[test]
fn check_with_a_config_that_does_not_parse_fails_it_and_a_bad_wait_is_a_usage_error() {
    let dir = std::env::temp_dir().join(format!("relax-cli-check-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[mission]\nspeed = 4\n").unwrap();
    let (code, text) = run(relaxd().arg("check").arg("--config").arg(&cfg));
    assert_eq!(code, 1, "{text}");
    assert!(text.starts_with("FAIL config: "), "{text}");
    assert!(
        text.contains("bad.toml:2") && text.contains("speed"),
        "{text}"
    );
    let (code, text) = run(relaxd().args(["check", "--wait", "0"]));
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("the wait"), "{text}");
}

#[test]
fn unreadable_map_refuses_to_fly() {
    let (code, text) = run(relaxd().args([
        "--map",
        "/nonexistent/site.yaml",
        "--serial",
        "/dev/null",
        "--log",
        "text",
    ]));
    assert_ne!(code, 0);
    assert!(text.contains("/nonexistent/site.yaml"), "{text}");
}

#[test]
fn malformed_scenario_names_file_line_and_key() {
    let dir = std::env::temp_dir().join(format!("relax-cli-sc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let sc = dir.join("bad-scenario.toml");
    std::fs::write(
        &sc,
        "name = \"x\"\n[bounds]\nmin = [0, 0]\nmax = [10, 10]\n[start]\nx = 1\ny = 1\n[target]\nx = 5\ny = 5\n[vehicle]\nwingspan = 3\n",
    )
    .unwrap();
    let (code, text) = run(relax().args(["sim", "--lockstep", "--scenario"]).arg(&sc));
    assert_ne!(code, 0);
    assert!(text.contains("bad-scenario.toml:"), "{text}");
    assert!(text.contains("wingspan"), "{text}");
}

#[test]
fn unknown_scenario_lists_the_known_ones() {
    let (code, text) = run(relax().args(["sim", "--lockstep", "--scenario", "moon"]));
    assert_ne!(code, 0);
    assert!(text.contains("farm"), "{text}");
}

#[test]
fn out_of_range_mapper_settings_name_their_keys() {
    // GIVEN mapping mode with a matcher that would never iterate and a negative prior
    let dir = std::env::temp_dir().join(format!("relax-cli-slam-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("relaxd.toml");
    std::fs::write(
        &cfg,
        "[mapping]\nenabled = true\n[mapping.slam.matcher]\niterations_fine = 0\nprior_weight_rotation = -1.0\n",
    )
    .unwrap();
    // THEN relaxd refuses to start, naming both keys and the file
    let (code, text) = run(relaxd().arg("--config").arg(&cfg));
    assert_ne!(code, 0);
    assert!(
        text.contains("mapping.slam.matcher.iterations_fine must be within 1..=50, got 0"),
        "{text}"
    );
    assert!(
        text.contains("mapping.slam.matcher.prior_weight_rotation must be"),
        "{text}"
    );
    assert!(text.contains("relaxd.toml"), "{text}");
    // AND the benchmark refuses the same settings as --slam JSON before reading any log
    let (code, text) = run(relax().args([
        "bench",
        "slam",
        "--slam",
        r#"{"cells":8,"matcher":{"iterations_fine":0}}"#,
    ]));
    assert_ne!(code, 0);
    assert!(
        text.contains("--slam.cells must be within 16..=16384, got 8"),
        "{text}"
    );
    assert!(
        text.contains("--slam.matcher.iterations_fine must be"),
        "{text}"
    );
}

#[test]
fn a_bad_lidar_salt_is_named_before_anything_runs() {
    for sub in [&["eval"][..], &["bench", "slam"][..]] {
        let (code, text) = run(relax().args(sub).args(["--lidar-salt", "0xzz"]));
        assert_ne!(code, 0, "{text}");
        assert!(
            text.contains("--lidar-salt") && text.contains("0xzz"),
            "{sub:?}: {text}"
        );
    }
}

#[test]
fn negative_coordinates_need_no_equals_sign() {
    // The value after a coordinate flag is taken as its value, and the flag after it still parses.
    let (code, text) = run(relaxd().args([
        "--target",
        "-20,5",
        "--map-origin",
        "-3,-1",
        "--log",
        "text",
        "--print-config",
    ]));
    assert_eq!(code, 0, "{text}");
    let cfg: toml::Table = toml::from_str(&text).expect("TOML");
    assert_eq!(
        cfg["mission"]["target_m"],
        toml::Value::Array(vec![(-20.0).into(), 5.0.into()])
    );
    assert_eq!(
        cfg["planning"]["map_origin_in_local_m"],
        toml::Value::Array(vec![(-3.0).into(), (-1.0).into()])
    );
    // `--log` after the coordinate is a flag of its own: a bad value is its error.
    let (code, text) = run(relaxd().args(["--target", "-20,5", "--log", "bogus"]));
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("'--log <LOG>'"), "{text}");
    // A flag where a value should be is named as the bad value, not swallowed silently.
    let (code, text) = run(relaxd().args(["--target", "--log", "text"]));
    assert_eq!(code, 2, "{text}");
    // `relax plan` (flown in tests/cli_json.rs) and the survey circuit.
    let (code, text) = run(relax().args([
        "plan",
        "--map",
        "/nonexistent/m.yaml",
        "--from",
        "-3,-4",
        "--to",
        "20,-5",
    ]));
    assert_eq!(code, 1, "parsed, then the map is missing: {text}");
    assert!(text.contains("/nonexistent/m.yaml"), "{text}");
    let (code, text) = run(relax().args(["sim", "--circuit", "-1,-2;3,-4", "--lockstep"]));
    assert_eq!(code, 2, "{text}");
    assert!(
        text.contains("--survey"),
        "parsed, then refused without --survey: {text}"
    );
    let (code, text) = run(relax().args(["sim", "--survey", "--circuit", "-1,-2;x,-4"]));
    assert_eq!(code, 2, "{text}");
    assert!(
        text.contains("'--circuit <CIRCUIT>'") && text.contains("\"x,-4\""),
        "{text}"
    );
}

#[test]
fn a_negative_number_reaches_the_flags_own_check() {
    // Each flag takes a number; -1 must be judged as its value (never "unexpected argument").
    let cases: &[(&str, &[&str], &str)] = &[
        (
            "relaxd",
            &["--print-config", "--altitude", "-1"],
            "mission.altitude_m",
        ),
        (
            "relaxd",
            &["--print-config", "--time-limit", "-1"],
            "mission.time_limit_s",
        ),
        ("relaxd", &["check", "--wait", "-1"], "the wait"),
        ("relaxd", &["check", "--lidar-seconds", "-1"], "-1"),
        (
            "relax",
            &[
                "plan", "--map", "m", "--from", "0,0", "--to", "1,1", "--radius", "-1",
            ],
            "--radius",
        ),
        (
            "relax",
            &[
                "plan", "--map", "m", "--from", "0,0", "--to", "1,1", "--margin", "-1",
            ],
            "--margin",
        ),
        (
            "relax",
            &[
                "plan", "--map", "m", "--from", "0,0", "--to", "1,1", "--seed", "-1",
            ],
            "--seed",
        ),
        ("relax", &["sim", "--seed", "-1"], "--seed"),
        ("relax", &["sim", "--instance", "-1"], "--instance"),
        ("relax", &["sim", "--gcs-port", "-1"], "--gcs-port"),
        (
            "relax",
            &["sim", "--lidar-fail-after", "-1"],
            "--lidar-fail-after",
        ),
        ("relax", &["eval", "--episodes", "-1"], "--episodes"),
        ("relax", &["eval", "--seed", "-1"], "--seed"),
        ("relax", &["eval", "--threads", "-1"], "--threads"),
        (
            "relax",
            &["eval", "--replan-latency", "-1"],
            "--replan-latency",
        ),
        ("relax", &["eval", "--lidar-salt", "-1"], "--lidar-salt"),
        (
            "relax",
            &["eval", "--heading-error-deg", "-1"],
            "--heading-error-deg",
        ),
        (
            "relax",
            &["eval", "--heading-error-tau-s", "0"],
            "--heading-error-tau-s",
        ),
        ("relax", &["train", "--seed", "-1"], "--seed"),
        ("relax", &["train", "--episodes", "-1"], "--episodes"),
        (
            "relax",
            &["train", "--finetune-episodes", "-1"],
            "--finetune-episodes",
        ),
        (
            "relax",
            &["train", "--eval-episodes", "-1"],
            "--eval-episodes",
        ),
        ("relax", &["bench", "plan", "--seeds", "-1"], "--seeds"),
        (
            "relax",
            &["bench", "plan", "--ompl", "--ompl-runs", "-1"],
            "--ompl-runs",
        ),
        (
            "relax",
            &["bench", "slam", "--max-scans", "-1"],
            "--max-scans",
        ),
        (
            "relax",
            &["bench", "slam", "--survey-seeds", "-1"],
            "--survey-seeds",
        ),
        (
            "relax",
            &["bench", "slam", "--loc-seeds", "-1"],
            "--loc-seeds",
        ),
        (
            "relax",
            &["bench", "slam", "--lidar-salt", "-1"],
            "--lidar-salt",
        ),
        ("relax", &["bench", "env", "--beams", "-1"], "--beams"),
        ("relax", &["bench", "env", "--steps", "-1"], "--steps"),
        ("relax", &["bench", "env", "--runs", "-1"], "--runs"),
        (
            "relax",
            &["bench", "decision", "--episodes", "-1"],
            "--episodes",
        ),
    ];
    for (bin, args, names) in cases {
        let mut cmd = if *bin == "relaxd" { relaxd() } else { relax() };
        let (code, text) = run(cmd.args(*args));
        assert_eq!(code, 2, "{bin} {args:?}: {text}");
        assert!(
            !text.contains("unexpected argument"),
            "{bin} {args:?}: {text}"
        );
        assert!(text.contains(names), "{bin} {args:?} names {names}: {text}");
    }
}

#[test]
fn choices_are_listed_in_the_help_and_in_the_error() {
    let cases: &[(&str, &[&str], &str, &str)] = &[
        ("relaxd", &[], "--log", "journald"),
        ("relaxd", &[], "--start", "command"),
        ("relax", &["plan"], "--planner", "lazy-theta-star"),
        ("relax", &["sim"], "--autopilot", "standin"),
        ("relax", &["sim"], "--start", "pilot"),
        ("relax", &["eval"], "--rows", "paper"),
        ("relax", &["train"], "--algorithm", "d3qn"),
        ("relax", &["bench", "plan"], "--maps", "rects41"),
    ];
    for (bin, sub, flag, choice) in cases {
        let cmd = || if *bin == "relaxd" { relaxd() } else { relax() };
        let (code, help) = run(cmd().args(*sub).arg("--help"));
        assert_eq!(code, 0, "{help}");
        // The flag's entry: its line and the indented lines under it, to the next flag.
        let start = help
            .find(&format!("  {flag} "))
            .unwrap_or_else(|| panic!("{bin} {sub:?} --help has no {flag}:\n{help}"));
        let entry = &help[start..];
        let end = entry[2..].find("\n  -").map_or(entry.len(), |e| e + 2);
        let entry = &entry[..end];
        assert!(
            (entry.contains("[possible values:") || entry.contains("Possible values:"))
                && entry.contains(choice),
            "{bin} {sub:?} {flag}: {entry}"
        );
        let (code, text) = run(cmd().args(*sub).args([*flag, "bogus"]));
        assert_eq!(code, 2, "{text}");
        assert!(
            text.contains("invalid value 'bogus'")
                && text.contains("[possible values:")
                && text.contains(choice),
            "{bin} {sub:?} {flag} bogus: {text}"
        );
    }
}

#[test]
fn flags_a_mode_would_ignore_are_refused_naming_both() {
    let cases: &[(&str, &[&str], &[&str])] = &[
        (
            "relax",
            &["sim", "--survey", "--lockstep"],
            &["--survey", "--lockstep"],
        ),
        (
            "relax",
            &["sim", "--circuit", "1,2"],
            &["--circuit", "--survey"],
        ),
        (
            "relax",
            &["sim", "--autopilot", "px4", "--lockstep"],
            &["--autopilot px4", "--lockstep"],
        ),
        (
            "relax",
            &["sim", "--lockstep", "--instance", "3"],
            &["--lockstep", "--instance"],
        ),
        (
            "relax",
            &["sim", "--lockstep", "--start", "pilot"],
            &["--lockstep", "--start"],
        ),
        (
            "relax",
            &["sim", "--lockstep", "--gcs-port", "14560"],
            &["--lockstep", "--gcs-port"],
        ),
        (
            "relax",
            &["sim", "--lockstep", "--lidar-fail-after", "3"],
            &["--lockstep", "--lidar-fail-after"],
        ),
        (
            "relax",
            &["sim", "--serve", "--config", "x.toml"],
            &["--serve", "--config"],
        ),
        (
            "relax",
            &["sim", "--serve", "--no-plan"],
            &["--serve", "--no-plan"],
        ),
        (
            "relax",
            &["sim", "--serve", "--start", "pilot"],
            &["--serve", "--start"],
        ),
        (
            "relax",
            &["sim", "--serve", "--gps-denied"],
            &["--serve", "--gps-denied"],
        ),
        (
            "relax",
            &["sim", "--survey", "--config", "x.toml"],
            &["--survey", "--config"],
        ),
        (
            "relax",
            &["sim", "--survey", "--no-plan"],
            &["--survey", "--no-plan"],
        ),
        (
            "relax",
            &["sim", "--survey", "--start", "pilot"],
            &["--survey", "--start"],
        ),
        (
            "relax",
            &["sim", "--survey", "--gps-denied"],
            &["--survey", "--gps-denied"],
        ),
        (
            "relax",
            &["sim", "--survey", "--lidar-fail-after", "3"],
            &["--survey", "--lidar-fail-after"],
        ),
        (
            "relax",
            &["sim", "--gps-denied", "--config", "x.toml"],
            &["--gps-denied", "--config"],
        ),
        (
            "relax",
            &["sim", "--gps-denied", "--no-plan"],
            &["--gps-denied", "--no-plan"],
        ),
        (
            "relax",
            &["sim", "--px4-dir", "/x"],
            &["--px4-dir", "--autopilot px4"],
        ),
        (
            "relax",
            &["sim", "--no-netns"],
            &["--no-netns", "--autopilot px4"],
        ),
        (
            "relax",
            &["sim", "--autopilot", "px4", "--instance", "12"],
            &["--instance", "--autopilot px4"],
        ),
        (
            "relax",
            &["train", "--resume", "ck", "--seed", "3"],
            &["--resume", "--seed"],
        ),
        (
            "relax",
            &["train", "--resume", "ck", "--config", "t.toml"],
            &["--resume", "--config"],
        ),
        (
            "relax",
            &["train", "--finetune-scenario", "arena"],
            &["--finetune-scenario", "--finetune-episodes"],
        ),
        (
            "relax",
            &["bench", "plan", "--ompl-runs", "3"],
            &["--ompl-runs", "--ompl"],
        ),
        (
            "relax",
            &["bench", "plan", "--ompl", "--ompl-json", "o.json"],
            &["--ompl", "--ompl-json"],
        ),
        (
            "relaxd",
            &["--print-config", "check"],
            &["--print-config", "check"],
        ),
        (
            "relaxd",
            &["--json"],
            &["--json", "check", "--print-config"],
        ),
    ];
    for (bin, args, names) in cases {
        let mut cmd = if *bin == "relaxd" { relaxd() } else { relax() };
        let (code, text) = run(cmd.args(*args));
        assert_eq!(code, 2, "{bin} {args:?}: {text}");
        for n in *names {
            assert!(text.contains(n), "{bin} {args:?} names {n}: {text}");
        }
    }
}

#[test]
fn relax_sim_exit_statuses_tell_errors_from_outcomes() {
    let dir = std::env::temp_dir().join(format!("relax-cli-exit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // GIVEN the open field with a time limit too short to get there
    let empty = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/sitl/empty.toml"))
        .unwrap()
        .replace("time_limit_s = 120.0", "time_limit_s = 8.0");
    let sc = dir.join("short.toml");
    std::fs::write(&sc, empty).unwrap();
    let out = dir.join("out");
    // THEN the mission's outcome is its own status: down short of the target, missed
    let (code, text) = run(relax()
        .args(["sim", "--lockstep", "--scenario"])
        .arg(&sc)
        .arg("--out")
        .arg(&out));
    assert_eq!(code, 5, "{text}");
    assert!(text.contains("missed"), "{text}");
    // AND a runtime error is 1 (a config file that is not there)
    let (code, text) = run(relax()
        .args([
            "sim",
            "--lockstep",
            "--config",
            "/nonexistent/relaxd.toml",
            "--out",
        ])
        .arg(&out));
    assert_eq!(code, 1, "{text}");
    assert!(text.contains("/nonexistent/relaxd.toml"), "{text}");
    // AND a usage error is 2, clap's or relax's own
    let (code, _) = run(relax().args(["sim", "--no-such-flag"]));
    assert_eq!(code, 2);
    let (code, _) = run(relax().args(["sim", "--autopilot", "px4", "--lockstep"]));
    assert_eq!(code, 2);
    // AND `relax --help` lists them
    let (_, help) = run(relax().arg("--help"));
    assert!(help.contains("Exit status: 0 done"), "{help}");
}

#[test]
fn relax_plan_defaults_are_relaxds() {
    let relaxd = relax::route::PlanningConfig::default();
    let (_, help) = run(relax().args(["plan", "--help"]));
    let default_of = |flag: &str| {
        let line = help
            .lines()
            .find(|l| l.trim_start().starts_with(&format!("{flag} ")))
            .unwrap_or_else(|| panic!("no {flag} in {help}"));
        let d = line.split("[default: ").nth(1).expect("a default");
        d[..d.find(']').unwrap()].to_string()
    };
    assert_eq!(default_of("--planner"), relaxd.planner);
    assert_eq!(
        default_of("--radius").parse::<f64>().unwrap(),
        relaxd.inflate.vehicle_radius_m
    );
    assert_eq!(
        default_of("--margin").parse::<f64>().unwrap(),
        relaxd.inflate.margin_m
    );
    assert_eq!(default_of("--seed").parse::<u64>().unwrap(), relaxd.seed);
}

#[test]
fn signing_key_is_made_once_and_a_bad_key_file_is_a_configuration_error() {
    use std::os::unix::fs::PermissionsExt;
    let dir = std::env::temp_dir().join(format!("relax-cli-sign-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let key = dir.join("mavlink-signing.key");
    let (code, text) = run(relaxd().arg("signing-key").arg("--out").arg(&key));
    assert_eq!(code, 0, "{text}");
    let meta = std::fs::metadata(&key).unwrap();
    assert_eq!(meta.permissions().mode() & 0o777, 0o600);
    let hex = std::fs::read_to_string(&key).unwrap();
    assert_eq!(hex.trim().len(), 64, "{hex}");
    assert!(hex.trim().bytes().all(|b| b.is_ascii_hexdigit()), "{hex}");
    // Never overwritten.
    let (code, text) = run(relaxd().arg("signing-key").arg("--out").arg(&key));
    assert_eq!(code, 1, "{text}");
    assert_eq!(std::fs::read_to_string(&key).unwrap(), hex);

    // Readable by the group: relaxd stops at start-up, exit 2, naming the file and why.
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o640)).unwrap();
    let cfg = dir.join("signing.toml");
    std::fs::write(
        &cfg,
        format!(
            "[autopilot.signing]\nenabled = true\nkey_file = \"{}\"\n",
            key.display()
        ),
    )
    .unwrap();
    let (code, text) = run(relaxd().arg("--config").arg(&cfg).args([
        "--serial",
        "/dev/does-not-exist-relax",
        "--mavlink",
        "udpin:127.0.0.1:0",
        "--log",
        "text",
    ]));
    assert_eq!(code, 2, "{text}");
    assert!(text.contains("mavlink-signing.key"), "{text}");
    assert!(text.contains("readable by others"), "{text}");
    assert!(
        !text.contains("does-not-exist"),
        "the key is read before the ports: {text}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
