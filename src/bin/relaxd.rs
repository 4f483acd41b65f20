//! `relaxd`: the relax flight daemon. Parses arguments, loads the config, sets up logging and
//! runs [`relax::daemon::run`]; everything else lives in the library.

use anyhow::{Context, Result, bail};
use clap::Parser;
use relax::config::Config;
use relax::config::parse_xy;
use relax::daemon::exit_status;
use relax::mission::{Outcome, StartMode};
use std::path::PathBuf;
use std::process::ExitCode;

/// The relax flight daemon: flies a PX4 drone with one 2D lidar to its target, dodging what it sees.
#[derive(Parser, Debug)]
#[command(
    version,
    about,
    // The statuses are relax::daemon::exit_status; tests/systemd_unit.rs checks that this list
    // names each of them and that the unit restarts after none of the mission outcomes.
    after_help = "Exit status: 0 target reached (or stopped with no mission), 1 runtime error, \
                  2 usage or configuration error, 3 mission aborted (landed or never flew), \
                  4 handed back to the pilot, 5 time limit (landed where it was). \
                  The systemd unit restarts relaxd only after 1 (or a crash or the watchdog)."
)]
struct Args {
    /// Config file (TOML). Default: /etc/relaxd/relaxd.toml if it exists, else built-in defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The lidar's serial device (overrides lidar.port).
    #[arg(long)]
    serial: Option<String>,
    /// The autopilot connection string, e.g. udpin:0.0.0.0:14540 or serial:/dev/serial0:921600
    /// (overrides autopilot.connection).
    #[arg(long)]
    mavlink: Option<String>,
    /// Mission target "X,Y": metres east,north of the autopilot's local origin (overrides
    /// mission.target_m).
    #[arg(long, value_parser = parse_xy)]
    target: Option<[f64; 2]>,
    /// Survey map (ROS map_server YAML) to plan the mission on before takeoff (overrides
    /// planning.map).
    #[arg(long)]
    map: Option<PathBuf>,
    /// Where the map frame's origin is in PX4's local frame, "X,Y" metres (overrides
    /// planning.map_origin_in_local_m).
    #[arg(long, value_parser = parse_xy, allow_hyphen_values = true)]
    map_origin: Option<[f64; 2]>,
    /// Who starts the mission (overrides mission.start): pilot (arms and switches to
    /// Offboard), command (MAV_CMD_MISSION_START to relaxd's component), or auto (the
    /// simulator's: relaxd arms by itself; refused on a serial autopilot link).
    #[arg(long, value_enum)]
    start: Option<StartArg>,
    /// Cruise altitude, metres (overrides mission.altitude_m).
    #[arg(long)]
    altitude: Option<f64>,
    /// Mission time limit, seconds (overrides mission.time_limit_s).
    #[arg(long)]
    time_limit: Option<f64>,
    /// Print the effective configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Log format: auto (journald under systemd, else text), journald, text.
    #[arg(long, default_value = "auto")]
    log: String,
}

#[derive(Copy, Clone, Debug, clap::ValueEnum)]
enum StartArg {
    Pilot,
    Command,
    Auto,
}

fn init_logging(kind: &str) -> Result<()> {
    use tracing_subscriber::prelude::*;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let journald = match kind {
        "journald" => true,
        "text" => false,
        "auto" => std::env::var_os("JOURNAL_STREAM").is_some(),
        other => bail!("--log {other:?}: expected auto, journald or text"),
    };
    if journald {
        let layer = tracing_journald::layer().context("cannot connect to journald")?;
        tracing_subscriber::registry()
            .with(filter)
            .with(layer)
            .init();
    } else {
        tracing_subscriber::registry()
            .with(filter)
            .with(
                tracing_subscriber::fmt::layer()
                    .with_writer(std::io::stderr)
                    .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr())),
            )
            .init();
    }
    Ok(())
}

fn load_config(args: &Args) -> Result<Config> {
    let default_path = PathBuf::from("/etc/relaxd/relaxd.toml");
    let file = match &args.config {
        Some(p) => Some(p.clone()),
        None if default_path.exists() => Some(default_path),
        None => None,
    };
    let mut cfg = match &file {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    if let Some(p) = &file
        && cfg.mission.start == StartMode::Auto
    {
        bail!(
            "{}: mission.start = \"auto\" makes relaxd arm by itself, which only the simulator may ask for: give --start auto on the command line",
            p.display()
        );
    }
    if let Some(s) = args.start {
        cfg.mission.start = match s {
            StartArg::Pilot => StartMode::Pilot,
            StartArg::Command => StartMode::Command,
            StartArg::Auto => StartMode::Auto,
        };
    }
    if let Some(s) = &args.serial {
        cfg.lidar.port = s.clone();
    }
    if let Some(m) = &args.mavlink {
        cfg.autopilot.connection = m.clone();
    }
    if let Some(t) = args.target {
        cfg.mission.target_m = Some(t);
    }
    if let Some(m) = &args.map {
        cfg.planning.map = Some(m.clone());
    }
    if let Some(o) = args.map_origin {
        cfg.planning.map_origin_in_local_m = o;
    }
    if let Some(a) = args.altitude {
        cfg.mission.altitude_m = a;
    }
    if let Some(t) = args.time_limit {
        cfg.mission.time_limit_s = t;
    }
    cfg.validate(std::path::Path::new("<command line>"))?;
    if cfg.mission.start == StartMode::Auto && cfg.autopilot.connection.starts_with("serial:") {
        bail!(
            "--start auto is for the simulator: refused on the serial autopilot link {} (use pilot or command)",
            cfg.autopilot.connection
        );
    }
    Ok(cfg)
}

async fn shutdown_signal() {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term = match signal(SignalKind::terminate()) {
        Ok(s) => s,
        Err(_) => return std::future::pending().await,
    };
    tokio::select! {
        _ = term.recv() => {}
        _ = tokio::signal::ctrl_c() => {}
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    let cfg = match load_config(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("relaxd: {e:#}");
            return ExitCode::from(exit_status::USAGE);
        }
    };
    if args.print_config {
        match toml::to_string_pretty(&cfg) {
            Ok(s) => {
                print!("{s}");
                return ExitCode::SUCCESS;
            }
            Err(e) => {
                eprintln!("relaxd: cannot print config: {e}");
                return ExitCode::from(exit_status::RUNTIME_ERROR);
            }
        }
    }
    if let Err(e) = init_logging(&args.log) {
        eprintln!("relaxd: {e:#}");
        return ExitCode::from(exit_status::USAGE);
    }
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("relaxd: cannot start the runtime: {e}");
            return ExitCode::from(exit_status::RUNTIME_ERROR);
        }
    };
    if cfg.mission.start == StartMode::Auto {
        tracing::warn!("--start auto: relaxd will arm and take off by itself (simulator only)");
    }
    match rt.block_on(relax::daemon::run(cfg, shutdown_signal())) {
        Ok(Some(Outcome::Reached)) => {
            tracing::info!("mission complete: target reached");
            ExitCode::from(exit_status::REACHED)
        }
        Ok(Some(other)) => {
            tracing::warn!("mission ended: {other:?}");
            ExitCode::from(other.exit_status())
        }
        Ok(None) => ExitCode::from(exit_status::REACHED),
        Err(e) => {
            tracing::error!("{e}");
            eprintln!("relaxd: {e}");
            ExitCode::from(exit_status::RUNTIME_ERROR)
        }
    }
}
