//! `--json`: every command that runs in a moment here, run with it; stdout must be exactly one
//! line, one JSON document with the command's fields, and the human text must go to stderr.

use std::path::{Path, PathBuf};
use std::process::Command;

fn relax() -> Command {
    Command::new(env!("CARGO_BIN_EXE_relax"))
}

fn relaxd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_relaxd"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("relax-json-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `cmd`; asserts its exit status, that every stdout line is JSON and that there is one;
/// returns the document and stderr.
fn json_of(cmd: &mut Command, status: i32) -> (serde_json::Value, String) {
    let out = cmd.output().expect("binary runs");
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert_eq!(
        out.status.code(),
        Some(status),
        "{cmd:?}\nstdout:\n{stdout}\nstderr:\n{stderr}"
    );
    let docs: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| {
            serde_json::from_str(l).unwrap_or_else(|e| {
                panic!("{cmd:?}: a stdout line is not JSON ({e}): {l:?}\nstderr:\n{stderr}")
            })
        })
        .collect();
    assert_eq!(docs.len(), 1, "{cmd:?}: one document on stdout:\n{stdout}");
    (docs.into_iter().next().unwrap(), stderr)
}

fn has(v: &serde_json::Value, keys: &[&str]) {
    for k in keys {
        assert!(v.get(k).is_some(), "{k} missing in {v}");
    }
}

#[test]
fn sim_lockstep() {
    let dir = scratch("sim");
    let (v, err) = json_of(
        relax()
            .args([
                "sim",
                "--lockstep",
                "--scenario",
                "empty",
                "--json",
                "--out",
            ])
            .arg(&dir),
        0,
    );
    has(
        &v,
        &[
            "scenario",
            "seed",
            "outcome",
            "collisions",
            "time_s",
            "path_m",
            "touchdown_m",
            "png",
        ],
    );
    assert_eq!(v["outcome"], "reached");
    // The status notes and the summary line are the text, on stderr.
    assert!(err.contains("empty seed 1: reached"), "{err}");
    // `--json` is global: before the subcommand too.
    let (w, _) = json_of(
        relax()
            .args([
                "--json",
                "sim",
                "--lockstep",
                "--scenario",
                "empty",
                "--out",
            ])
            .arg(&dir),
        0,
    );
    assert_eq!(w, v);
}

#[test]
fn eval() {
    let (v, err) = json_of(
        relax().args([
            "eval",
            "--scenario",
            "empty",
            "--episodes",
            "2",
            "--no-plan",
            "--json",
        ]),
        0,
    );
    let rows = v.as_array().expect("an array of rows");
    assert_eq!(rows.len(), 1);
    has(
        &rows[0],
        &[
            "name",
            "episodes",
            "success_rate",
            "collision_rate",
            "missed_rate",
            "timeout_rate",
            "path_ratio",
            "mean_time_s",
            "infer_p50_us",
            "infer_p99_us",
        ],
    );
    assert!(err.contains("| policy | episodes |"), "the table: {err}");
}

/// The empty scenario's survey map, saved as a ROS map pair in `dir`.
fn empty_map(dir: &Path) -> PathBuf {
    let sc = relax::sim::scenario::Scenario::builtin("empty").unwrap();
    let yaml = dir.join("empty.yaml");
    relax::mapping::map_file::save_map(&yaml, &relax::sim::survey::survey_map(&sc, 0.1)).unwrap();
    yaml
}

#[test]
fn plan_with_relaxd_defaults_and_negative_coordinates() {
    let dir = scratch("plan");
    let yaml = empty_map(&dir);
    let (v, err) = json_of(
        relax()
            .args([
                "plan", "--json", "--from", "-3,-4", "--to", "20,-5", "--map",
            ])
            .arg(&yaml)
            .arg("--out")
            .arg(&dir),
        0,
    );
    has(
        &v,
        &[
            "planner",
            "radius_m",
            "margin_m",
            "waypoints",
            "length_m",
            "raw_length_m",
            "checks",
            "iterations",
            "ms",
            "waypoints_json",
            "waypoints_csv",
            "png",
        ],
    );
    // No flags: relaxd's own planner and inflation.
    let relaxd = relax::route::PlanningConfig::default();
    assert_eq!(v["planner"], relaxd.planner.as_str());
    assert_eq!(v["radius_m"], relaxd.inflate.vehicle_radius_m);
    assert_eq!(v["margin_m"], relaxd.inflate.margin_m);
    let straight = (23.0f64).hypot(1.0);
    let length = v["length_m"].as_f64().unwrap();
    assert!(
        (length - straight).abs() < 0.5,
        "{length} m, not ~{straight:.1}"
    );
    assert!(err.contains("wrote "), "{err}");
    // A spelling the planner factory took before the choices were listed still works.
    let (v, _) = json_of(
        relax()
            .args(["plan", "--json", "--from", "0,0", "--to", "5,0"])
            .args(["--planner", "rrtconnect", "--map"])
            .arg(&yaml)
            .arg("--out")
            .arg(&dir),
        0,
    );
    assert_eq!(v["planner"], "rrt-connect");
}

/// A CARMEN log of a laser turning slowly in the middle of a 10 m square room.
fn room_log(path: &Path) {
    let mut text = String::new();
    for k in 0..40 {
        let (x, y, th) = (0.02 * k as f64, 0.0, 0.01 * k as f64);
        let ranges: Vec<String> = (0..181)
            .map(|i| {
                let a = th - std::f64::consts::FRAC_PI_2 + (i as f64).to_radians();
                let (c, s) = (a.cos(), a.sin());
                // The distance to the wall along each axis (none along an axis it runs beside).
                let to_wall = |p: f64, d: f64| {
                    if d.abs() < 1e-9 {
                        f64::INFINITY
                    } else {
                        (5.0f64.copysign(d) - p) / d
                    }
                };
                format!("{:.3}", to_wall(x, c).min(to_wall(y, s)))
            })
            .collect();
        let t = 1.0 + 0.1 * k as f64;
        text.push_str(&format!(
            "FLASER 181 {} {x} {y} {th} {x} {y} {th} {t} host {t}\n",
            ranges.join(" ")
        ));
    }
    std::fs::write(path, text).unwrap();
}

#[test]
fn map() {
    let dir = scratch("map");
    let log = dir.join("room.clf");
    room_log(&log);
    let (v, err) = json_of(
        relax()
            .args(["map", "--json", "--log"])
            .arg(&log)
            .arg("--out")
            .arg(&dir),
        0,
    );
    has(
        &v,
        &[
            "scans",
            "seconds",
            "width",
            "height",
            "resolution_m",
            "yaml",
            "png",
            "trajectory",
        ],
    );
    assert_eq!(v["scans"], 40);
    assert!(Path::new(v["yaml"].as_str().unwrap()).exists());
    assert!(err.contains("40 scans"), "{err}");
}

#[test]
fn train() {
    let dir = scratch("train");
    let (v, err) = json_of(
        relax()
            .args(["train", "--json", "--episodes", "2", "--eval-episodes", "1"])
            .arg("--out")
            .arg(dir.join("m.onnx")),
        0,
    );
    has(
        &v,
        &[
            "algorithm",
            "seconds",
            "episodes",
            "steps",
            "updates",
            "eval",
            "onnx",
            "qnet",
            "card",
        ],
    );
    has(
        &v["eval"],
        &[
            "scenario",
            "episodes",
            "success_rate",
            "collision_rate",
            "timeout_rate",
            "shield",
        ],
    );
    assert_eq!(v["episodes"], 2);
    assert!(err.contains("trained d3qn"), "{err}");
}

#[test]
fn bench_env_and_decision() {
    let (v, err) = json_of(
        relax().args([
            "bench", "env", "--beams", "8,36", "--steps", "500", "--runs", "1", "--json",
        ]),
        0,
    );
    let rows = v.as_array().expect("one row per beam count");
    assert_eq!(rows.len(), 2);
    has(
        &rows[0],
        &["beams", "best_steps_per_cpu_s", "met", "fingerprint"],
    );
    assert!(err.contains("| beams |"), "{err}");
    let (v, _) = json_of(
        relax().args([
            "bench",
            "decision",
            "--scenario",
            "empty",
            "--episodes",
            "1",
            "--json",
        ]),
        0,
    );
    has(&v, &["decisions", "p50_us", "p99_us", "max_us"]);
}

#[test]
fn bench_plan() {
    let (v, err) = json_of(
        relax().args([
            "bench",
            "plan",
            "--seeds",
            "1",
            "--maps",
            "maze",
            "--maps-dir",
            "/nonexistent/relax-maps",
            "--json",
        ]),
        0,
    );
    let rows = v["rows"].as_array().expect("rows");
    assert!(!rows.is_empty());
    has(&rows[0], &["map", "planner", "runs", "successes"]);
    assert!(err.contains("benchmark maps skipped"), "{err}");
}

#[test]
fn relaxd_check_and_print_config() {
    let (v, err) = json_of(
        relaxd().args([
            "check",
            "--json",
            "--serial",
            "/dev/does-not-exist-relax",
            "--mavlink",
            "udpin:127.0.0.1:0",
            "--wait",
            "0.5",
            "--log",
            "text",
        ]),
        1,
    );
    has(&v, &["flight_could_start", "ok", "warn", "fail", "items"]);
    assert_eq!(v["flight_could_start"], false);
    let items = v["items"].as_array().unwrap();
    assert_eq!(
        items.len() as u64,
        v["ok"].as_u64().unwrap() + v["warn"].as_u64().unwrap() + v["fail"].as_u64().unwrap()
    );
    assert!(items.iter().any(|i| {
        i["level"] == "fail"
            && i["item"] == "lidar"
            && i["detail"]
                .as_str()
                .unwrap()
                .contains("/dev/does-not-exist-relax")
    }));
    assert!(err.contains("relaxd check: no flight"), "{err}");

    // A config that does not parse: the one FAIL item, as JSON too.
    let dir = scratch("check");
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[mission]\nspeed = 4\n").unwrap();
    let (v, _) = json_of(relaxd().args(["check", "--json", "--config"]).arg(&cfg), 1);
    assert_eq!(v["fail"], 1);
    assert_eq!(v["items"][0]["item"], "config");

    let (v, _) = json_of(
        relaxd().args(["--print-config", "--json", "--target", "-20,5"]),
        0,
    );
    assert_eq!(v["mission"]["target_m"], serde_json::json!([-20.0, 5.0]));
    assert_eq!(
        v["planning"]["planner"],
        relax::route::PlanningConfig::default().planner.as_str()
    );
}
