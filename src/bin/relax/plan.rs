//! `relax plan`: a path on a saved map, as waypoints (JSON, CSV) and a PNG.

use super::cli::{self, emit_json};
use anyhow::{Context, Result};
use relax::config::parse_xy;
use relax::route::PlanningConfig;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    /// The map's YAML file.
    #[arg(long)]
    map: PathBuf,
    /// Start "X,Y" in the map frame, metres.
    #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
    from: [f64; 2],
    /// Goal "X,Y" in the map frame, metres.
    #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
    to: [f64; 2],
    /// Planner (relaxd's `planning.planner`).
    #[arg(
        long,
        default_value_t = PlanningConfig::default().planner,
        value_parser = clap::builder::PossibleValuesParser::new(cli::planner_values())
    )]
    planner: String,
    /// Vehicle radius used for inflation, metres (relaxd's `planning.inflate.vehicle_radius_m`).
    #[arg(long, default_value_t = PlanningConfig::default().inflate.vehicle_radius_m,
          value_parser = cli::non_negative, allow_negative_numbers = true)]
    radius: f64,
    /// Extra safety margin beyond the radius, metres (relaxd's `planning.inflate.margin_m`).
    #[arg(long, default_value_t = PlanningConfig::default().inflate.margin_m,
          value_parser = cli::non_negative, allow_negative_numbers = true)]
    margin: f64,
    /// Seed of the sampling planners (relaxd's `planning.seed`).
    #[arg(long, default_value_t = PlanningConfig::default().seed, allow_negative_numbers = true)]
    seed: u64,
    /// Output folder (waypoints.json, waypoints.csv, plan.png).
    #[arg(long, default_value = "out")]
    out: PathBuf,
}

pub fn plan(args: PlanArgs, json: bool) -> Result<ExitCode> {
    use relax::planning::{CostGrid, InflateOptions, OccGrid, PlanOptions, plan_on_map};
    let image = relax::mapping::map_file::load_map(&args.map)?;
    let grid = OccGrid::try_from_map(&image)?;
    // relaxd's inflation (its unknown-cell policy too), with the flags' radius and margin.
    let opts = PlanOptions {
        seed: args.seed,
        inflate: InflateOptions {
            vehicle_radius_m: args.radius,
            margin_m: args.margin,
            ..PlanningConfig::default().inflate
        },
        ..PlanOptions::default()
    };
    let t0 = std::time::Instant::now();
    let path = plan_on_map(&grid, args.from, args.to, &args.planner, &opts)?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let json_path = args.out.join("waypoints.json");
    let csv_path = args.out.join("waypoints.csv");
    let png_path = args.out.join("plan.png");
    relax::planning::api::write_json(
        &path,
        std::fs::File::create(&json_path)
            .with_context(|| format!("cannot create {}", json_path.display()))?,
    )?;
    relax::planning::api::write_csv(
        &path.waypoints,
        std::fs::File::create(&csv_path)
            .with_context(|| format!("cannot create {}", csv_path.display()))?,
    )?;
    let cost = CostGrid::new(&grid, &opts.inflate, Some(args.from))?;
    relax::planning::render::write_plan_png(
        &png_path,
        &grid,
        &cost,
        &path.shortcut,
        args.from,
        args.to,
    )
    .with_context(|| format!("cannot write {}", png_path.display()))?;
    println!(
        "{}: {} waypoints, {:.1} m (raw {:.1} m), {} checks, {:.1} ms including inflation",
        path.planner,
        path.waypoints.len(),
        path.length_m,
        path.raw_length_m,
        path.checks,
        ms
    );
    println!(
        "wrote {}, {}, {}",
        json_path.display(),
        csv_path.display(),
        png_path.display()
    );
    if json {
        emit_json(&serde_json::json!({
            "planner": path.planner,
            "radius_m": args.radius,
            "margin_m": args.margin,
            "waypoints": path.waypoints.len(),
            "length_m": path.length_m,
            "raw_length_m": path.raw_length_m,
            "checks": path.checks,
            "iterations": path.iterations,
            "ms": ms,
            "waypoints_json": json_path.display().to_string(),
            "waypoints_csv": csv_path.display().to_string(),
            "png": png_path.display().to_string(),
        }))?;
    }
    Ok(ExitCode::SUCCESS)
}
