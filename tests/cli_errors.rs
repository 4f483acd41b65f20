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
