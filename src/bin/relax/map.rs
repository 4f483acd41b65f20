//! `relax map`: a map (PGM + YAML, PNG, trajectory) from a recorded CARMEN laser log.

use super::cli::emit_json;
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};

#[derive(clap::Args, Debug)]
pub struct MapArgs {
    /// The laser log: CARMEN .clf, or .clf.bz2 (decompressed with the system's bzip2).
    #[arg(long)]
    log: PathBuf,
    /// Output folder (map.yaml, map.pgm, map.png, trajectory.csv).
    #[arg(long, default_value = "out")]
    out: PathBuf,
}

/// A CARMEN log as plain text: `.bz2` files are decompressed with the system's `bzip2` into a
/// temporary file (the library reads plain text only, to keep the daemon free of a codec).
pub fn plain_log(path: &Path) -> Result<(PathBuf, Option<tempfile_guard::Guard>)> {
    if path.extension().is_some_and(|e| e == "bz2") {
        let out = std::env::temp_dir().join(format!(
            "relax-{}-{}",
            std::process::id(),
            path.file_stem().and_then(|s| s.to_str()).unwrap_or("log")
        ));
        let file = std::fs::File::create(&out)
            .with_context(|| format!("cannot create {}", out.display()))?;
        let status = Command::new("bzip2")
            .arg("-dc")
            .arg(path)
            .stdout(file)
            .status()
            .with_context(|| {
                format!(
                    "cannot run bzip2 to decompress {} (install it: apt-get install bzip2)",
                    path.display()
                )
            })?;
        if !status.success() {
            bail!("bzip2 failed on {}: {status}", path.display());
        }
        Ok((out.clone(), Some(tempfile_guard::Guard(out))))
    } else {
        Ok((path.to_path_buf(), None))
    }
}

pub mod tempfile_guard {
    /// Removes a temporary file when dropped.
    pub struct Guard(pub std::path::PathBuf);
    impl Drop for Guard {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

pub fn map(args: MapArgs, json: bool) -> Result<ExitCode> {
    use relax::mapping::bench::{BenchOptions, build_map_from_log};
    let (log, _guard) = plain_log(&args.log)?;
    let t0 = std::time::Instant::now();
    let (image, trajectory) = build_map_from_log(&log, &BenchOptions::default())?;
    let secs = t0.elapsed().as_secs_f64();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let yaml = args.out.join("map.yaml");
    relax::mapping::map_file::save_map(&yaml, &image)?;
    let traj = args.out.join("trajectory.csv");
    relax::mapping::map_file::save_trajectory(&traj, trajectory.iter().copied())?;
    let png = args.out.join("map.png");
    let grid = relax::planning::OccGrid::try_from_map(&image)?;
    let cost = relax::planning::CostGrid::new(
        &grid,
        &relax::planning::InflateOptions {
            vehicle_radius_m: 0.0,
            ..Default::default()
        },
        None,
    )?;
    let track: Vec<[f64; 2]> = trajectory.iter().map(|(_, p)| [p.x, p.y]).collect();
    let (first, last) = (
        track.first().copied().unwrap_or([0.0; 2]),
        track.last().copied().unwrap_or([0.0; 2]),
    );
    relax::planning::render::write_plan_png(&png, &grid, &cost, &track, first, last)
        .with_context(|| format!("cannot write {}", png.display()))?;
    println!(
        "{} scans in {:.1} s: map {} x {} cells at {} m; wrote {}, {}, {}",
        trajectory.len(),
        secs,
        image.width,
        image.height,
        image.resolution,
        yaml.display(),
        png.display(),
        traj.display()
    );
    if json {
        emit_json(&serde_json::json!({
            "scans": trajectory.len(),
            "seconds": secs,
            "width": image.width,
            "height": image.height,
            "resolution_m": image.resolution,
            "yaml": yaml.display().to_string(),
            "png": png.display().to_string(),
            "trajectory": traj.display().to_string(),
        }))?;
    }
    Ok(ExitCode::SUCCESS)
}
