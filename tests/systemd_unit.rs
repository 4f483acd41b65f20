//! The shipped service files: `systemd/relaxd.service`, `systemd/relaxd.toml` and the udev rule
//! it depends on. The unit must restart relaxd after a crash, a runtime error or the watchdog,
//! and never after a mission outcome; it must wait for the lidar and never make relaxd arm by
//! itself; the configuration it runs with must be the Pi's wiring and the built-in defaults.

use relax::config::Config;
use relax::daemon::exit_status;
use relax::mission::StartMode;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

/// A unit file as (section, key, value) in file order; a key given twice appears twice, as
/// systemd reads list settings. Comments and blank lines are skipped, `\` continues a line.
fn parse_unit(text: &str) -> Vec<(String, String, String)> {
    let mut out = Vec::new();
    let mut section = String::new();
    let mut pending = String::new();
    for raw in text.lines() {
        let line = raw.trim();
        if pending.is_empty() && (line.is_empty() || line.starts_with('#') || line.starts_with(';'))
        {
            continue;
        }
        if let Some(cont) = line.strip_suffix('\\') {
            pending.push_str(cont);
            pending.push(' ');
            continue;
        }
        let line = std::mem::take(&mut pending) + line;
        if line.starts_with('[') && line.ends_with(']') {
            section = line[1..line.len() - 1].to_string();
            continue;
        }
        let (key, value) = line
            .split_once('=')
            .unwrap_or_else(|| panic!("not a key=value line: {line:?}"));
        out.push((
            section.clone(),
            key.trim().to_string(),
            value.trim().to_string(),
        ));
    }
    out
}

struct Unit(Vec<(String, String, String)>);

impl Unit {
    fn shipped() -> Unit {
        let text = std::fs::read_to_string(repo("systemd/relaxd.service")).expect("unit file");
        Unit(parse_unit(&text))
    }

    /// Every value of `key` in `section`, in order.
    fn all(&self, section: &str, key: &str) -> Vec<&str> {
        self.0
            .iter()
            .filter(|(s, k, _)| s == section && k == key)
            .map(|(_, _, v)| v.as_str())
            .collect()
    }

    /// The value in force: the last one.
    fn get(&self, section: &str, key: &str) -> Option<&str> {
        self.all(section, key).last().copied()
    }

    /// A list setting: the words of every line (an empty assignment resets the list).
    fn list(&self, section: &str, key: &str) -> Vec<String> {
        let mut words = Vec::new();
        for v in self.all(section, key) {
            if v.is_empty() {
                words.clear();
            }
            words.extend(v.split_whitespace().map(str::to_string));
        }
        words
    }
}

/// The exit statuses `relaxd --help` documents: the numbers that open each item of its
/// "Exit status:" sentence.
fn documented_exit_statuses() -> Vec<u8> {
    let out = Command::new(env!("CARGO_BIN_EXE_relaxd"))
        .arg("--help")
        .output()
        .expect("relaxd runs");
    assert!(out.status.success());
    let help = String::from_utf8(out.stdout).expect("utf-8");
    let (_, after) = help
        .split_once("Exit status:")
        .unwrap_or_else(|| panic!("relaxd --help documents no exit status:\n{help}"));
    let sentence = after.split_once('.').map_or(after, |(s, _)| s);
    sentence
        .split(',')
        .map(|item| {
            let n = item.split_whitespace().next().unwrap_or_default();
            n.parse()
                .unwrap_or_else(|_| panic!("{item:?} does not start with a status"))
        })
        .collect()
}

#[test]
fn the_help_documents_exactly_the_exit_statuses_relaxd_uses() {
    assert_eq!(documented_exit_statuses(), exit_status::ALL.to_vec());
}

#[test]
fn the_unit_restarts_after_failures_but_never_after_a_mission_outcome() {
    let unit = Unit::shipped();
    // on-failure: an unclean signal, a non-zero status not excluded below, the watchdog, a
    // start timeout. A clean exit (0, SIGTERM) is never restarted.
    assert_eq!(unit.get("Service", "Restart"), Some("on-failure"));
    let prevent: Vec<u8> = unit
        .list("Service", "RestartPreventExitStatus")
        .iter()
        .map(|w| {
            w.parse()
                .unwrap_or_else(|_| panic!("RestartPreventExitStatus={w}: not a status"))
        })
        .collect();
    for code in exit_status::NO_RESTART {
        assert!(
            prevent.contains(&code),
            "exit status {code} is a mission outcome (or a usage error) but RestartPreventExitStatus={prevent:?} restarts after it"
        );
    }
    // Every status relaxd documents is either restarted on purpose (1) or prevented (0 is a
    // clean exit under on-failure).
    for code in documented_exit_statuses() {
        match code {
            exit_status::RUNTIME_ERROR => assert!(
                !prevent.contains(&code),
                "a runtime error (exit {code}) must restart the service"
            ),
            exit_status::REACHED => {}
            other => assert!(
                prevent.contains(&other),
                "documented exit status {other} restarts the service"
            ),
        }
    }
    let watchdog = unit
        .get("Service", "WatchdogSec")
        .expect("WatchdogSec is set");
    let secs: f64 = watchdog
        .trim_end_matches('s')
        .parse()
        .unwrap_or_else(|_| panic!("WatchdogSec={watchdog}: expected seconds"));
    // relaxd pings the watchdog every second from its decision loop.
    assert!(
        secs >= 2.0,
        "WatchdogSec={watchdog} is too tight for a 1 s ping"
    );
    assert_eq!(unit.get("Service", "Type"), Some("notify"));
}

#[test]
fn the_unit_never_starts_a_mission_by_itself_and_names_no_port() {
    let unit = Unit::shipped();
    let exec = unit.get("Service", "ExecStart").expect("ExecStart");
    let args: Vec<&str> = exec.split_whitespace().collect();
    assert!(
        args.windows(2)
            .any(|w| w == ["--config", "/etc/relaxd/relaxd.toml"]),
        "ExecStart={exec}"
    );
    assert!(
        !args.iter().any(|a| a.starts_with("--start")),
        "ExecStart={exec}: the start mode belongs in the configuration, and never auto"
    );
    assert!(!exec.contains("auto"), "ExecStart={exec}");
    // The ports come from the configuration, which the tests below tie to the Pi's wiring.
    for flag in ["--serial", "--mavlink"] {
        assert!(
            !args.iter().any(|a| a.starts_with(flag)),
            "ExecStart={exec} overrides the configuration with {flag}"
        );
    }
    // relaxd refuses start = "auto" from a file; the shipped one must not even say it.
    let cfg = Config::load(&repo("systemd/relaxd.toml")).expect("the shipped config loads");
    assert_ne!(cfg.mission.start, StartMode::Auto);
    let text = std::fs::read_to_string(repo("systemd/relaxd.toml")).unwrap();
    let table: toml::Table = toml::from_str(&text).unwrap();
    assert_eq!(
        table["mission"].get("start").and_then(|v| v.as_str()),
        Some("pilot")
    );
}

#[test]
fn the_shipped_config_is_the_built_in_defaults_and_the_pis_wiring() {
    let path = repo("systemd/relaxd.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    // Read as relaxd reads it (over the defaults), and on its own (every key as written).
    let loaded = Config::load(&path).expect("the shipped config loads");
    let alone: Config = toml::from_str(&text).expect("the shipped config deserialises");
    assert_eq!(loaded, Config::default());
    assert_eq!(alone, Config::default());
    assert_eq!(
        Config::default().autopilot.connection,
        "serial:/dev/serial0:921600"
    );
    assert_eq!(Config::default().lidar.port, "/dev/rplidar");
}

/// systemd's unit name for a device path (`systemd-escape --path`), for the plain names used
/// here: letters, digits, `_` and `/`.
fn device_unit(path: &str) -> String {
    let p = path.trim_matches('/');
    assert!(
        p.chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '/'),
        "{path}: escape it properly"
    );
    format!("{}.device", p.replace('/', "-"))
}

#[test]
fn the_unit_waits_for_the_lidar_and_may_open_both_ports() {
    let unit = Unit::shipped();
    let lidar = device_unit(&Config::default().lidar.port);
    assert_eq!(lidar, "dev-rplidar.device");
    assert!(
        unit.list("Unit", "BindsTo").contains(&lidar),
        "BindsTo={lidar} missing"
    );
    assert!(
        unit.list("Unit", "After").contains(&lidar),
        "After={lidar} missing"
    );
    // The device unit exists only for a device udev tags for systemd.
    let rule = std::fs::read_to_string(repo("firmware-config/99-rplidar.rules")).unwrap();
    let rule_line = rule
        .lines()
        .find(|l| !l.trim_start().starts_with('#') && l.contains("10c4"))
        .expect("the CP210x rule");
    assert!(rule_line.contains(r#"SYMLINK+="rplidar""#), "{rule_line}");
    assert!(rule_line.contains(r#"TAG+="systemd""#), "{rule_line}");
    // DevicePolicy=closed: every tty relaxd opens must be allowed. The A1's CP210x is a
    // ttyUSB; /dev/serial0 is ttyAMA (PL011) or ttyS (mini UART).
    assert_eq!(unit.get("Service", "DevicePolicy"), Some("closed"));
    let allowed = unit.all("Service", "DeviceAllow");
    for dev in ["char-ttyUSB", "char-ttyAMA", "char-ttyS"] {
        assert!(
            allowed
                .iter()
                .any(|a| a.split_whitespace().collect::<Vec<_>>() == [dev, "rw"]),
            "DeviceAllow={dev} rw missing: {allowed:?}"
        );
    }
    assert!(
        unit.list("Service", "SupplementaryGroups")
            .contains(&"dialout".to_string())
    );
}

#[test]
fn systemd_analyze_verify_accepts_the_unit_where_it_is_installed() {
    // An addition to the checks above, which run without it.
    let probe = Command::new("systemd-analyze").arg("--version").output();
    if probe.is_err() {
        eprintln!("systemd-analyze is not installed: unit not verified by systemd");
        return;
    }
    // The shipped ExecStart names the installed binary; verify checks that it exists.
    let dir = std::env::temp_dir().join(format!("relax-unit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = std::fs::read_to_string(repo("systemd/relaxd.service")).unwrap();
    let text = text.replace("/usr/local/bin/relaxd", env!("CARGO_BIN_EXE_relaxd"));
    let path = dir.join("relaxd.service");
    std::fs::write(&path, text).unwrap();
    let out = Command::new("systemd-analyze")
        .args(["verify", "--man=no"])
        .arg(&path)
        .output()
        .expect("systemd-analyze runs");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(out.status.success(), "systemd-analyze verify: {stderr}");
    // verify exits 0 on an unknown key or a bad value, only warning: none may name the unit.
    let warnings: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("relaxd.service"))
        .collect();
    assert!(warnings.is_empty(), "systemd-analyze verify: {warnings:#?}");
}
