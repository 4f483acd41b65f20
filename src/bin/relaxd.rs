//! `relaxd`: the relax flight daemon. Parses arguments, loads the config, sets up logging and
//! runs [`relax::daemon::run`] (or, for `relaxd check`, the preflight check of
//! [`relax::preflight`]); everything else lives in the library.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use relax::config::{Config, ConfigError, parse_xy};
use relax::daemon::exit_status;
use relax::mission::{Outcome, StartMode};
use std::path::{Path, PathBuf};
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
                  The systemd unit restarts relaxd only after 1 (or a crash or the watchdog).\n\
                  relaxd check: 0 a flight could start (every item OK or WARN), 1 an item FAILed \
                  (or the check could not run), 2 usage error."
)]
struct Args {
    #[command(subcommand)]
    command: Option<Sub>,
    /// Config file (TOML). Default: /etc/relaxd/relaxd.toml if it exists, else built-in defaults.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// The lidar's serial device (overrides lidar.port).
    #[arg(long, global = true)]
    serial: Option<String>,
    /// The autopilot connection string, e.g. udpin:0.0.0.0:14540 or serial:/dev/serial0:921600
    /// (overrides autopilot.connection).
    #[arg(long, global = true)]
    mavlink: Option<String>,
    /// Mission target "X,Y": metres east,north of the autopilot's local origin, or of the
    /// survey map's origin with --target-frame map (overrides mission.target_m).
    #[arg(long, global = true, value_parser = parse_xy, allow_hyphen_values = true)]
    target: Option<[f64; 2]>,
    /// The frame of the target and waypoints (overrides mission.target_frame): local (PX4's
    /// local frame of this boot) or map (the survey map's, placed before planning).
    #[arg(long, global = true, value_enum)]
    target_frame: Option<TargetFrameArg>,
    /// Survey map (ROS map_server YAML) to plan the mission on before takeoff (overrides
    /// planning.map).
    #[arg(long, global = true)]
    map: Option<PathBuf>,
    /// Where the map frame's origin is in PX4's local frame, "X,Y" metres (overrides
    /// planning.map_origin_in_local_m).
    #[arg(long, global = true, value_parser = parse_xy, allow_hyphen_values = true)]
    map_origin: Option<[f64; 2]>,
    /// Who starts the mission (overrides mission.start): pilot (arms and switches to
    /// Offboard), command (MAV_CMD_MISSION_START to relaxd's component), or auto (the
    /// simulator's: relaxd arms by itself; refused on a serial autopilot link).
    #[arg(long, global = true, value_enum)]
    start: Option<StartArg>,
    /// Cruise altitude, metres (overrides mission.altitude_m).
    #[arg(long, global = true, allow_negative_numbers = true)]
    altitude: Option<f64>,
    /// Mission time limit, seconds (overrides mission.time_limit_s).
    #[arg(long, global = true, allow_negative_numbers = true)]
    time_limit: Option<f64>,
    /// The flight recorder: record into this folder, or into this file when the name ends in
    /// `.mcap` (either enables the recorder), or `off` (overrides the `[recorder]` section).
    #[arg(long, global = true, value_name = "DIR|FILE.mcap|off")]
    record: Option<PathBuf>,
    /// Print the effective configuration (TOML; JSON with --json) and exit. Not with a
    /// subcommand.
    #[arg(long)]
    print_config: bool,
    /// Log format.
    #[arg(long, global = true, value_enum, default_value_t = LogArg::Auto)]
    log: LogArg,
    /// Machine-readable output of `relaxd check` and `--print-config`: stdout carries one JSON
    /// document (docs/cli.md). A flight has no stdout output: it logs to stderr or journald.
    #[arg(long, global = true, display_order = 100)]
    json: bool,
}

/// `--log`.
/// `--target-frame`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
enum TargetFrameArg {
    /// PX4's local frame of this boot.
    Local,
    /// The survey map's frame.
    Map,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
enum LogArg {
    /// journald under systemd (`JOURNAL_STREAM` set), else text.
    Auto,
    /// The systemd journal.
    Journald,
    /// Text lines on stderr.
    Text,
}

#[derive(Subcommand, Debug)]
enum Sub {
    /// Preflight check: opens the lidar and listens to PX4 with the same configuration and
    /// flags relaxd flies with, reads the map and the model, and prints one line per item
    /// (OK, WARN or FAIL). It only reads: it never arms, changes a mode or sends a setpoint.
    Check(CheckArgs),
    /// Makes a MAVLink 2 signing key for `[autopilot.signing]`: 32 random bytes from the
    /// operating system, written as 64 hex digits to a new file with mode 0600 (an existing
    /// file is never overwritten). Nothing else is read or started.
    SigningKey(SigningKeyArgs),
}

#[derive(clap::Args, Debug)]
struct SigningKeyArgs {
    /// The file to create, e.g. /var/lib/relaxd/mavlink-signing.key (autopilot.signing.key_file).
    #[arg(long)]
    out: PathBuf,
}

/// `relaxd signing-key`: 0 written, 1 not (the file exists, or cannot be created).
fn signing_key(a: &SigningKeyArgs) -> ExitCode {
    use relax::autopilot::signing::{SigningKey, write_key_file};
    let written = SigningKey::generate().and_then(|k| write_key_file(&a.out, &k));
    match written {
        Ok(()) => {
            eprintln!(
                "relaxd: wrote a MAVLink signing key to {} (mode 0600); the ground station needs the same key",
                a.out.display()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("relaxd: cannot write {}: {e}", a.out.display());
            ExitCode::from(exit_status::RUNTIME_ERROR)
        }
    }
}

#[derive(clap::Args, Debug)]
struct CheckArgs {
    /// How long each item may wait, seconds: the lidar to answer and scan, PX4's heartbeat,
    /// PX4's answers (0.5-120).
    #[arg(long, default_value_t = 5.0, allow_negative_numbers = true)]
    wait: f64,
    /// How long the lidar's scan rate and returns are measured, seconds (0.5-60).
    #[arg(long, default_value_t = 2.0, allow_negative_numbers = true)]
    lidar_seconds: f64,
}

/// `relaxd check`'s exit statuses (the flight's are [`exit_status`]).
mod check_status {
    /// Every item OK or WARN: a flight could start.
    pub const FLIGHT_COULD_START: u8 = 0;
    /// An item FAILed, or the check could not run.
    pub const FAILED: u8 = 1;
    /// A bad flag or value.
    pub const USAGE: u8 = relax::daemon::exit_status::USAGE;
}

#[derive(Copy, Clone, Debug, clap::ValueEnum)]
enum StartArg {
    Pilot,
    Command,
    Auto,
}

/// Sets up logging; `default_level` applies unless RUST_LOG is set.
fn init_logging(kind: LogArg, default_level: &str) -> Result<()> {
    use tracing_subscriber::prelude::*;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_level));
    let journald = match kind {
        LogArg::Journald => true,
        LogArg::Text => false,
        LogArg::Auto => std::env::var_os("JOURNAL_STREAM").is_some(),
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

/// The config file relaxd reads: `--config`, else /etc/relaxd/relaxd.toml if it exists.
fn config_file(args: &Args) -> Option<PathBuf> {
    let default_path = PathBuf::from("/etc/relaxd/relaxd.toml");
    match &args.config {
        Some(p) => Some(p.clone()),
        None if default_path.exists() => Some(default_path),
        None => None,
    }
}

/// `mission.start = "auto"` written in a config file: refused (only the command line may ask).
fn auto_start_in_file(cfg: &Config, file: Option<&Path>) -> Option<String> {
    let p = file?;
    (cfg.mission.start == StartMode::Auto).then(|| {
        format!(
            "{}: mission.start = \"auto\" makes relaxd arm by itself, which only the simulator may ask for: give --start auto on the command line",
            p.display()
        )
    })
}

/// `--start auto` on a serial autopilot link: refused (it is the simulator's).
fn auto_start_on_serial(cfg: &Config) -> Option<String> {
    (cfg.mission.start == StartMode::Auto && cfg.autopilot.connection.starts_with("serial:"))
        .then(|| {
            format!(
                "--start auto is for the simulator: refused on the serial autopilot link {} (use pilot or command)",
                cfg.autopilot.connection
            )
        })
}

fn load_config(args: &Args) -> Result<Config> {
    let file = config_file(args);
    let mut cfg = match &file {
        Some(p) => Config::load(p)?,
        None => Config::default(),
    };
    if let Some(why) = auto_start_in_file(&cfg, file.as_deref()) {
        bail!(why);
    }
    apply_overrides(args, &mut cfg);
    cfg.validate(Path::new("<command line>"))?;
    if let Some(why) = auto_start_on_serial(&cfg) {
        bail!(why);
    }
    Ok(cfg)
}

/// The command line's flags laid over the configuration.
fn apply_overrides(args: &Args, cfg: &mut Config) {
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
    if let Some(f) = args.target_frame {
        cfg.mission.target_frame = match f {
            TargetFrameArg::Local => relax::mission::TargetFrame::Local,
            TargetFrameArg::Map => relax::mission::TargetFrame::Map,
        };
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
    if let Some(r) = &args.record {
        cfg.recorder.enabled = r.as_os_str() != "off";
        if r.extension().is_some_and(|e| e == "mcap") {
            cfg.recorder.file = Some(r.clone());
        } else if cfg.recorder.enabled {
            cfg.recorder.directory = r.clone();
        }
    }
}

/// `relaxd check`: the configuration as relaxd would run with it (its problems become FAIL
/// lines, the valid sections are still checked), then the lidar, PX4, the map and the model.
/// Exit 0 when a flight could start, 1 otherwise.
fn check(args: &Args, c: &CheckArgs) -> Result<ExitCode> {
    use relax::preflight::{ConfigFacts, judge, probe};
    let opts = match probe::ProbeOptions::new(c.wait, c.lidar_seconds) {
        Ok(o) => o,
        Err(e) => {
            eprintln!("relaxd check: {e}");
            return Ok(ExitCode::from(check_status::USAGE));
        }
    };
    init_logging(args.log, "warn")?;
    let file = config_file(args);
    let source = file
        .as_ref()
        .map_or("built-in defaults".to_string(), |p| p.display().to_string());
    let mut cfg = match &file {
        // Read without the range checks: validate() below reports them all.
        Some(p) => match Config::load_unvalidated(p) {
            Ok(cfg) => cfg,
            Err(e) => {
                // Nothing to check with: the file does not read or parse.
                let report = relax::preflight::Report {
                    lines: vec![relax::preflight::Line {
                        level: relax::preflight::Level::Fail,
                        item: "config".into(),
                        detail: format!("{e}; fix the file (systemd/relaxd.toml lists every key)"),
                    }],
                };
                print_report(&report, args.json)?;
                return Ok(ExitCode::from(check_status::FAILED));
            }
        },
        None => Config::default(),
    };
    let mut problems: Vec<String> = auto_start_in_file(&cfg, file.as_deref())
        .into_iter()
        .collect();
    apply_overrides(args, &mut cfg);
    let path = file.as_deref().unwrap_or(Path::new("<command line>"));
    match cfg.validate(path) {
        Ok(()) => {}
        Err(ConfigError::Invalid { problems: p, .. }) => problems.extend(p),
        Err(e) => problems.push(e.to_string()),
    }
    problems.extend(auto_start_on_serial(&cfg));
    if cfg.autopilot.signing.enabled
        && let Err(e) = relax::autopilot::signing::load_key_file(&cfg.autopilot.signing.key_file)
    {
        problems.push(e.to_string());
    }
    let config = ConfigFacts {
        source,
        problems,
        start: cfg.mission.start,
        target: cfg.mission.target_m,
        localization: cfg.localization.enabled,
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the runtime")?;
    tracing::info!("preflight check: only reading, commanding nothing");
    let facts = rt.block_on(probe::gather(&cfg, config, &opts));
    let report = judge(&facts);
    print_report(&report, args.json)?;
    use relax::preflight::Level;
    let (ok, warn, fail) = (
        report.count(Level::Ok),
        report.count(Level::Warn),
        report.count(Level::Fail),
    );
    if report.flight_could_start() {
        eprintln!("relaxd check: a flight could start ({ok} OK, {warn} WARN)");
        Ok(ExitCode::from(check_status::FLIGHT_COULD_START))
    } else {
        eprintln!("relaxd check: no flight: {fail} FAIL ({ok} OK, {warn} WARN)");
        Ok(ExitCode::from(check_status::FAILED))
    }
}

/// The check's report on stdout: one `OK`/`WARN`/`FAIL` line per item, or with `--json` one
/// document `{"flight_could_start", "ok", "warn", "fail", "items": [{"level", "item",
/// "detail"}]}`.
fn print_report(report: &relax::preflight::Report, json: bool) -> Result<()> {
    use relax::preflight::Level;
    if !json {
        for line in &report.lines {
            println!("{line}");
        }
        return Ok(());
    }
    let items: Vec<serde_json::Value> = report
        .lines
        .iter()
        .map(|l| {
            serde_json::json!({
                "level": l.level.tag().trim().to_lowercase(),
                "item": l.item,
                "detail": l.detail,
            })
        })
        .collect();
    let doc = serde_json::json!({
        "flight_could_start": report.flight_could_start(),
        "ok": report.count(Level::Ok),
        "warn": report.count(Level::Warn),
        "fail": report.count(Level::Fail),
        "items": items,
    });
    println!("{}", serde_json::to_string(&doc)?);
    Ok(())
}

/// Flags that would be ignored in the mode the command line asks for: a usage error naming them.
fn refused_combination(args: &Args) -> Option<&'static str> {
    match (&args.command, args.print_config, args.json) {
        (Some(Sub::Check(_)), true, _) => {
            Some("--print-config with `relaxd check`: give one (the check prints its own report)")
        }
        (Some(Sub::SigningKey(_)), true, _) => {
            Some("--print-config with `relaxd signing-key`: give one")
        }
        (Some(Sub::SigningKey(_)), _, true) => {
            Some("--json with `relaxd signing-key`: it prints nothing on stdout")
        }
        (None, false, true) => Some(
            "--json is for `relaxd check` and --print-config: a flight prints nothing on stdout (its log goes to stderr or journald)",
        ),
        _ => None,
    }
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

/// glibc's malloc tuned for a small resident set, before any thread starts.
fn tune_malloc() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets allocator parameters, and no other thread exists yet.
    unsafe {
        // A fixed mmap threshold: the grids and a plan's search arrays (0.5-4 MB each) are
        // mapped and handed back to the kernel when freed. By default glibc raises the
        // threshold after the first such free, and later ones stay in an arena: after a
        // re-plan on the blocking pool about 8 MB would stay resident for the rest of the flight.
        libc::mallopt(libc::M_MMAP_THRESHOLD, 128 * 1024);
        // Two arenas. The recorder's thread, the first other thread to allocate, takes the
        // second, so the decision loop never waits for a lock held at the recorder's lower
        // priority; the blocking pool's threads share the two. glibc otherwise gives each new
        // thread an arena of its own (up to 8 per core), and an arena is never handed back.
        libc::mallopt(libc::M_ARENA_MAX, 2);
    }
}

fn main() -> ExitCode {
    tune_malloc();
    let args = Args::parse();
    if let Some(why) = refused_combination(&args) {
        let _ =
            clap::Error::raw(clap::error::ErrorKind::ArgumentConflict, format!("{why}\n")).print();
        return ExitCode::from(exit_status::USAGE);
    }
    if let Some(Sub::SigningKey(a)) = &args.command {
        return signing_key(a);
    }
    if let Some(Sub::Check(c)) = &args.command {
        return match check(&args, c) {
            Ok(code) => code,
            Err(e) => {
                eprintln!("relaxd: {e:#}");
                ExitCode::FAILURE
            }
        };
    }
    let cfg = match load_config(&args) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("relaxd: {e:#}");
            return ExitCode::from(exit_status::USAGE);
        }
    };
    if args.print_config {
        let text = if args.json {
            serde_json::to_string(&cfg)
                .map(|s| s + "\n")
                .map_err(|e| e.to_string())
        } else {
            toml::to_string_pretty(&cfg).map_err(|e| e.to_string())
        };
        match text {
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
    if let Err(e) = init_logging(args.log, "info") {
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
            ExitCode::from(e.exit_status())
        }
    }
}
