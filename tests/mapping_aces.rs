//! Regression of the mapper on real laser data: the ACES log (data/slam), decompressed with the
//! `bzip2` tool into a temporary folder.

use relax::mapping::bench::{BenchOptions, bench_dataset};
use std::path::{Path, PathBuf};

/// The repository's data/slam (data/README.md).
fn slam_data() -> PathBuf {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("data/slam");
    assert!(
        dir.join("aces.clf.bz2").is_file(),
        "{} has no aces.clf.bz2",
        dir.display()
    );
    dir
}

/// Decompresses `name.clf.bz2` once per test process into the temp folder.
fn decompressed(dir: &Path, name: &str) -> Option<PathBuf> {
    let out = std::env::temp_dir().join(format!("relax-{}-{name}.clf", std::process::id()));
    if out.is_file() {
        return Some(out);
    }
    let src = dir.join(format!("{name}.clf.bz2"));
    let result = std::process::Command::new("bzip2")
        .arg("-dc")
        .arg(&src)
        .output()
        .ok()?;
    if !result.status.success() {
        println!("skipping: bzip2 -dc {} failed", src.display());
        return None;
    }
    std::fs::write(&out, result.stdout).ok()?;
    Some(out)
}

#[test]
fn aces_first_500_scans() {
    let dir = slam_data();
    let Some(clf) = decompressed(&dir, "aces") else {
        println!("skipping: could not decompress aces.clf.bz2 (is bzip2 installed?)");
        return;
    };
    let opts = BenchOptions {
        max_scans: Some(500),
        ..Default::default()
    };
    let r = bench_dataset(&clf, &dir.join("aces.relations"), &opts).expect("bench runs");
    println!(
        "ACES first 500 scans: {} relations, {:.4} +- {:.4} m, {:.3} +- {:.3} deg",
        r.relations_used, r.trans_mean_m, r.trans_std_m, r.rot_mean_deg, r.rot_std_deg
    );
    assert_eq!(r.scans, 500);
    assert!(r.relations_used > 50, "{}", r.relations_used);
    assert!(r.trans_mean_m < 0.10, "{:.4} m", r.trans_mean_m);
    assert!(r.rot_mean_deg < 1.5, "{:.3} deg", r.rot_mean_deg);
}

/// The full logs, for the figures in the report: `cargo test --test mapping_aces -- --ignored
/// --nocapture` (with optimisation: `CARGO_PROFILE_DEV_OPT_LEVEL=3` or `--release`).
#[test]
#[ignore]
fn full_logs_figures() {
    let dir = slam_data();
    // Optional overrides for tuning: RELAX_SLAM_BENCH='{"slam": {...}}' (BenchOptions as JSON).
    let opts: BenchOptions = std::env::var("RELAX_SLAM_BENCH")
        .ok()
        .map(|j| serde_json::from_str(&j).expect("RELAX_SLAM_BENCH is BenchOptions JSON"))
        .unwrap_or_default();
    for name in ["aces", "fr079"] {
        let Some(clf) = decompressed(&dir, name) else {
            return;
        };
        let r =
            bench_dataset(&clf, &dir.join(format!("{name}.relations")), &opts).expect("bench runs");
        if let Ok(dir) = std::env::var("RELAX_SLAM_MAP_DIR") {
            let (map, _) = relax::mapping::build_map_from_log(&clf, &opts).expect("map builds");
            relax::mapping::save_map(Path::new(&dir).join(format!("{name}.yaml")), &map)
                .expect("map saved");
        }
        if let Ok(dir) = std::env::var("RELAX_SLAM_TRAJ_DIR") {
            let text: String = r
                .trajectory
                .iter()
                .map(|(t, p)| format!("{t:.6} {} {} {}\n", p.x, p.y, p.yaw))
                .collect();
            std::fs::write(Path::new(&dir).join(format!("{name}.traj")), text)
                .expect("trajectory written");
        }
        println!(
            "{name}: {} scans, {} relations ({} missing): {:.4} +- {:.4} m, {:.3} +- {:.3} deg; \
             {:.1} s wall, {:.0} scans/s, realtime x{:.1}; local: {:?}",
            r.scans,
            r.relations_used,
            r.relations_missing,
            r.trans_mean_m,
            r.trans_std_m,
            r.rot_mean_deg,
            r.rot_std_deg,
            r.wall_s,
            r.scans_per_s,
            r.realtime_factor,
            r.local
        );
    }
}

/// `relax bench slam --json` reports the issue's fields for both logs (plus the peak memory),
/// the SITL survey, and the target lines in its table.
#[test]
fn bench_slam_reports_the_issue_fields() {
    let dir = slam_data();
    if std::process::Command::new("bzip2")
        .arg("--help")
        .output()
        .is_err()
    {
        println!("skipping: bzip2 is not installed");
        return;
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_relax"))
        .args([
            "bench",
            "slam",
            "--max-scans",
            "300",
            "--survey-seeds",
            "2",
            "--loc-seeds",
            "3",
            "--json",
            "--data",
        ])
        .arg(&dir)
        .output()
        .expect("relax runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    // With --json stdout is the one document; the table goes to stderr.
    assert_eq!(stdout.lines().count(), 1, "{stdout}");
    let last = stdout.lines().last().expect("output");
    let v: serde_json::Value = serde_json::from_str(last).expect("stdout is JSON");
    for ds in ["aces", "fr079"] {
        for field in [
            "trans_mean_m",
            "trans_std_m",
            "rot_mean_deg",
            "rot_std_deg",
            "scans_per_s",
            "realtime_factor",
            "peak_rss_mib",
        ] {
            assert!(v[ds].get(field).is_some(), "{ds}.{field} missing: {last}");
        }
    }
    assert!(
        v["aces"]["trans_mean_m"].as_f64().is_some_and(|t| t < 0.2),
        "{last}"
    );
    let survey = &v["sitl_survey"];
    assert!(survey["ate_m"].as_f64().is_some_and(|a| a < 0.30), "{last}");
    // Aligned, the error can only shrink (measured: 0.191 m against 0.210 m unaligned).
    let aligned = survey["ate_aligned_m"].as_f64().expect("ate_aligned_m");
    assert!(
        aligned <= survey["ate_m"].as_f64().unwrap() && aligned < 0.25,
        "{last}"
    );
    assert!(
        survey["frame_yaw_deg"]
            .as_f64()
            .is_some_and(|d| d.abs() < 3.0),
        "{last}"
    );
    assert!(
        survey["map"]["recall"].as_f64().is_some_and(|r| r > 0.8),
        "{last}"
    );
    assert!(
        stderr.contains("| aces | relax (loop closure) |"),
        "{stderr}"
    );
    assert!(stderr.contains("target: ACES real-time factor"), "{stderr}");
    // The survey over seeds 1 and 2: each row, and the targets judged on their mean.
    let seeds = &v["sitl_survey_seeds"];
    let rows = seeds["seeds"].as_array().expect("sitl_survey_seeds.seeds");
    assert_eq!(rows.len(), 2, "{last}");
    assert_eq!(rows[0], *survey, "seed 1 is the sitl_survey row");
    let mean = (rows[0]["ate_m"].as_f64().unwrap() + rows[1]["ate_m"].as_f64().unwrap()) / 2.0;
    assert!(
        (seeds["ate_mean_m"].as_f64().unwrap() - mean).abs() < 1e-12,
        "{last}"
    );
    for field in ["ate_aligned_mean_m", "precision_mean", "recall_mean"] {
        assert!(seeds[field].as_f64().is_some(), "{field} missing: {last}");
    }
    assert!(stderr.contains("| **mean of 2 seeds** |"), "{stderr}");
    // The GPS-denied circuit over seeds 1-3: every flight scored, and seed 1 as the test
    // `circuit_without_gps_on_relax_odometry_keeps_px4_estimate_bounded` measures it.
    let loc = &v["sitl_gps_denied"];
    let flights = loc["flights"].as_array().expect("sitl_gps_denied.flights");
    assert_eq!(flights.len(), 3, "{last}");
    assert_eq!(loc["seeds"].as_u64(), Some(3), "{last}");
    let flown = flights.iter().filter(|f| f["flown"] == true).count();
    assert_eq!(loc["flown"].as_u64(), Some(flown as u64), "{last}");
    assert_eq!(flights[0]["flown"], true, "{last}");
    assert!(
        flights[0]["rms_m"].as_f64().is_some_and(|r| r < 0.18),
        "{last}"
    );
    for field in ["rms_median_m", "max_median_m", "max_worst_m"] {
        assert!(loc[field].as_f64().is_some(), "{field} missing: {last}");
    }
    assert!(
        stderr.contains("| SITL GPS-denied circuit (arena, lockstep) |"),
        "{stderr}"
    );
    assert!(
        stderr.contains(
            "target: SITL survey ATE RMS (aligned, the TUM definition), mean of 2 seeds at most 0.05 m"
        ) && stderr.contains(
            "target: SITL survey ATE RMS in PX4's frame (no alignment), mean of 2 seeds at most 0.05 m"
        ),
        "{stderr}"
    );
}
