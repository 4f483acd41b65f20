//! `relax`: the bench tool: simulate, evaluate, benchmark, map, plan and train.
//! Argument parsing and printing only; the work is in the library. The conventions every
//! command shares (exit statuses, `--json`) are in `relax/cli.rs` and docs/cli.md.

use anyhow::Result;
use clap::{Parser, Subcommand};
use cli::{emit_json, exit, parse_u64_hex, scenario_arg};
use relax::config::Config;
use relax::route::RoutePlanner;
use relax::sim::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[path = "relax/bench.rs"]
mod bench;
#[path = "relax/cli.rs"]
mod cli;
#[path = "relax/daemon.rs"]
mod daemon;
#[path = "relax/eval.rs"]
mod eval;
#[path = "relax/map.rs"]
mod map;
#[path = "relax/plan.rs"]
mod plan;
#[path = "relax/replay.rs"]
mod replay;
#[path = "relax/sim.rs"]
mod sim;
#[path = "relax/train.rs"]
mod train;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "relax bench tool: SITL missions, evaluation, benchmarks, maps, plans and training",
    after_help = exit::HELP
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
    /// Machine-readable output: stdout carries exactly one JSON document on one line (see
    /// docs/cli.md for each command's); the text the command prints goes to stderr.
    #[arg(long, global = true, display_order = 100)]
    json: bool,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Fly a mission in the SITL: the simulator plus `relaxd` as a child process, over a
    /// pseudo-terminal (lidar) and UDP (MAVLink), in real time.
    Sim(sim::SimArgs),
    /// Lockstep episodes (simulated time, no sockets), one row per policy, as a table.
    Eval(eval::EvalArgs),
    /// Plan a path on a saved map (ROS map_server YAML + PGM): waypoints as JSON and CSV, and a
    /// PNG of the map, its inflation and the path. The defaults are relaxd's `[planning]`.
    Plan(plan::PlanArgs),
    /// Build a map from a recorded laser log (CARMEN .clf or .clf.bz2): PGM + YAML, PNG and the
    /// trajectory (one pose per scan).
    Map(map::MapArgs),
    /// Train the re-planner's Q-network (D3QN or DQN) in the lockstep environment.
    Train(train::TrainArgs),
    /// Fly a flight recording (MCAP, from relaxd or `relax sim --record`) again through this
    /// build's flight core and report where its decisions differ. It exits 0 when they are
    /// identical, 7 when they differ, 1 when the file cannot be read or replayed.
    Replay(replay::ReplayArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: bench::BenchCmd,
    },
}

fn load_scenario(name: &str) -> Result<Scenario> {
    let p = Path::new(name);
    if name.ends_with(".toml") || p.exists() {
        Ok(Scenario::load(p)?)
    } else {
        Ok(Scenario::builtin(name)?)
    }
}

/// The survey map of a scenario as the mission planner sees it, with the map-to-local shift
/// (PX4's local origin is the scenario's start).
fn survey_planner(sc: &Scenario, cfg: &Config) -> Result<RoutePlanner> {
    let image = relax::sim::survey::survey_map(sc, 0.1);
    let mut planning = cfg.planning.clone();
    planning.map_origin_in_local_m = [-sc.start.x, -sc.start.y];
    Ok(RoutePlanner::from_image(
        &image,
        &planning,
        Path::new("<survey map>"),
    )?)
}

fn load_config(path: &Option<PathBuf>) -> Result<Config> {
    Ok(match path {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    })
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if cli.json
        && let Err(e) = cli::divert_stdout_for_json()
    {
        eprintln!("relax: --json: cannot set stdout aside: {e:#}");
        return ExitCode::from(exit::RUNTIME_ERROR);
    }
    // The in-process cores (lockstep sims, eval, train) log through tracing too; quiet unless
    // asked for (`RUST_LOG=relax::mission=trace` shows every navigator decision).
    if let Ok(filter) = tracing_subscriber::EnvFilter::try_from_default_env() {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .init();
    }
    let json = cli.json;
    let r = match cli.cmd {
        Cmd::Sim(a) => sim::sim(a, json),
        Cmd::Eval(a) => eval::eval(a, json),
        Cmd::Plan(a) => plan::plan(a, json),
        Cmd::Map(a) => map::map(a, json),
        Cmd::Train(a) => train::train(a, json),
        Cmd::Replay(a) => replay::replay(a, json),
        Cmd::Bench { what } => bench::bench(what, json),
    };
    match r {
        Ok(code) => code,
        Err(e) => ExitCode::from(cli::report_error(&e)),
    }
}
