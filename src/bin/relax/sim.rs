//! `relax sim`: relaxd, a child process, flies a mission (or maps a survey a scripted pilot
//! flies) in real time against a simulated world and A1, over a pseudo-terminal and UDP, with
//! the PX4 stand-in or the real PX4 v1.16 SITL as its autopilot. `--lockstep` flies the
//! stand-in mission in simulated time in-process; `--serve` runs the simulator alone.

use super::cli::{emit_json, exit, non_negative, scenario_arg, usage};
use super::daemon::Daemon;
use super::{load_config, load_scenario, survey_planner};
use anyhow::{Context, Result, bail};
use relax::flight::Flight;
use relax::sim::SimView;
use relax::sim::firmware::{
    FirmwarePorts, FirmwareSitl, OuterSockets, Px4Options, Px4Process, params_from_file,
};
use relax::sim::lockstep::{LockstepOptions, run_mission};
use relax::sim::pilot::{Pilot, PilotPhase, PilotPlan, StickCurve};
use relax::sim::px4::Px4Params;
use relax::sim::report::{MissionReport, SimOutcome};
use relax::sim::scenario::Scenario;
use relax::sim::server::{ServeEvent, ServeOptions, Server};
use relax::sim::sitl::{Sitl, SitlOptions};
use relax::sim::surroundings::Surroundings;
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// `relax sim`'s arguments.
#[derive(clap::Args, Debug)]
pub struct SimArgs {
    /// Scenario: a built-in name (empty, arena, farm, train, finetune, forest, warehouse) or a path to a scenario TOML.
    #[arg(long, default_value = "farm", value_parser = scenario_arg)]
    scenario: String,
    /// Seed for the random obstacles and the sensor noise.
    #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
    seed: u64,
    /// The autopilot: the PX4 stand-in, or the real PX4 v1.16 firmware as SITL (SIH physics;
    /// `scripts/setup-px4.sh` unpacks it). Only the stand-in flies in lockstep.
    #[arg(long, value_enum, default_value_t = Autopilot::Standin)]
    autopilot: Autopilot,
    /// Run the simulator alone for an external relaxd or script; print its pty path and UDP
    /// ports. No relaxd, so not with the flags of relaxd's flight.
    #[arg(long, conflicts_with_all = ["lockstep", "survey", "gps_denied", "config", "no_plan", "start", "lidar_fail_after"])]
    serve: bool,
    /// PX4 SITL instance number (shifts the UDP ports, for several simulators on one machine):
    /// 0-9 with --autopilot px4 (PX4's own range), 0-49 with the stand-in.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true,
          value_parser = clap::value_parser!(u8).range(0..=49))]
    instance: u8,
    /// Port the ground-station link sends to (PX4: 14550).
    #[arg(long, default_value_t = 14550, allow_negative_numbers = true)]
    gcs_port: u16,
    /// Fly in simulated time in-process (no child process, no sockets) instead of real time:
    /// the stand-in only, and none of the real-time flags.
    #[arg(long, conflicts_with_all = ["survey", "gps_denied", "instance", "gcs_port", "lidar_link", "start", "lidar_fail_after"])]
    lockstep: bool,
    /// Config file handed to relaxd.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where to write the PNG, relaxd's log and (with --autopilot px4) PX4's run folder.
    #[arg(long, default_value = "out")]
    out: PathBuf,
    /// `relax --json`: the result as one JSON object, the only stdout line.
    #[arg(skip)]
    json: bool,
    /// Fly straight for the target instead of along the path planned on the survey map.
    #[arg(long)]
    no_plan: bool,
    /// Also create this symlink to the lidar's pseudo-terminal (for --serve's external relaxd;
    /// a real-time flight makes it too).
    #[arg(long)]
    lidar_link: Option<PathBuf>,
    /// The survey in real time: a scripted pilot flies a circuit by stick in Position mode on
    /// the ground-station link, relaxd maps it as a passenger (mapping mode, 0.05 m cells,
    /// saved on disarm into `--out`), and the simulator's ground truth scores the saved map.
    /// Not with `--config`, `--lockstep`, `--serve`, `--gps-denied`, `--no-plan` or `--start`.
    #[arg(long, conflicts_with_all = ["config", "gps_denied", "no_plan", "start"])]
    survey: bool,
    /// The survey circuit, "X,Y;X,Y;..." in metres from the takeoff point (ENU); default: the
    /// arena's circuit (other scenarios need one). Only with --survey.
    #[arg(long, allow_hyphen_values = true, value_parser = circuit_arg)]
    circuit: Option<String>,
    /// The GPS-denied circuit: relaxd localizes in the arena's survey map and PX4 flies on its
    /// ODOMETRY alone (GPS off), round the arena and down at (0, -14). It writes relaxd's
    /// configuration itself: not with --survey, --config or --no-plan.
    #[arg(long, conflicts_with_all = ["config", "no_plan"])]
    gps_denied: bool,
    /// Who starts relaxd's mission: auto (relaxd arms by itself, the simulator's default),
    /// pilot or command (a script of yours is the pilot or the ground station).
    #[arg(long, value_enum, default_value_t = SimStart::Auto)]
    start: SimStart,
    /// Fault: the lidar goes silent for good this many seconds after the vehicle first armed.
    /// A real-time flight only (with --survey: --autopilot px4 only).
    #[arg(long, value_name = "SECONDS", value_parser = non_negative, allow_negative_numbers = true)]
    lidar_fail_after: Option<f64>,
    /// With --autopilot px4: the unpacked PX4 SITL bundle (default: $RELAX_PX4_DIR, or .px4/
    /// where scripts/setup-px4.sh unpacks it).
    #[arg(long)]
    px4_dir: Option<PathBuf>,
    /// With --autopilot px4: a PX4 parameter set at start, NAME=VALUE (repeatable), after
    /// those of firmware-config/px4-companion-telem2.params.
    #[arg(long = "px4-param", value_name = "NAME=VALUE", value_parser = px4_param_arg)]
    px4_params: Vec<String>,
    /// With --autopilot px4: run PX4 on the instance's own ports instead of in a private
    /// network namespace (which needs root; it is used when permitted).
    #[arg(long)]
    no_netns: bool,
    /// Record the flight as relaxd's flight recorder does (MCAP): into this file when the name
    /// ends in `.mcap`, else into a numbered file in this folder. `relax replay` flies it again.
    /// Without it relaxd records nothing here.
    #[arg(long, value_name = "DIR|FILE.mcap")]
    record: Option<PathBuf>,
}

/// Which autopilot flies.
#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
enum Autopilot {
    /// relax's PX4 stand-in (sim::px4), lockstep or real time.
    Standin,
    /// The real PX4 v1.16 SITL with SIH, real time.
    Px4,
}

/// `relax sim --start`: relaxd's `--start`.
#[derive(Copy, Clone, Debug, clap::ValueEnum)]
enum SimStart {
    Auto,
    Pilot,
    Command,
}

impl SimStart {
    fn as_str(self) -> &'static str {
        match self {
            SimStart::Auto => "auto",
            SimStart::Pilot => "pilot",
            SimStart::Command => "command",
        }
    }
}

/// The firmware configuration relax ships, applied to the real PX4 at start.
const FIRMWARE_PARAMS: &str = include_str!("../../../firmware-config/px4-companion-telem2.params");

/// A parameter's value in [`FIRMWARE_PARAMS`].
fn firmware_param(name: &str) -> Option<f64> {
    relax::sim::firmware::params_from_file(FIRMWARE_PARAMS)
        .ok()?
        .into_iter()
        .find(|(n, _)| n == name)
        .and_then(|(_, v)| v.parse().ok())
}

/// PX4 without GPS, on relax's ODOMETRY: the GPS-denied circuit's parameters.
const GPS_DENIED_PARAMS: &[(&str, &str)] = &[
    ("EKF2_GPS_CTRL", "0"),
    ("SYS_HAS_GPS", "0"),
    ("EKF2_EV_CTRL", "9"),
    // v1.16 takes its height from GPS by default, which holds a stale height with GPS off;
    // the barometer alone let it wander 1.3 m (the lidar then saw over the arena's boxes).
    // SIH's vehicle has a downward range finder.
    ("EKF2_HGT_REF", "2"),
    ("EKF2_RNG_CTRL", "2"),
    // A degraded match (quality 0) is PX4's own motion fed back: not fused.
    ("EKF2_EV_QMIN", "1"),
];

/// The autopilot side of a real-time flight.
enum Backend {
    StandIn {
        sitl: Box<Sitl>,
        server: Box<Server>,
        opts: ServeOptions,
    },
    Px4 {
        fw: Box<FirmwareSitl>,
        px4: Px4Process,
        ports: FirmwarePorts,
    },
}

impl Backend {
    fn stand_in(args: &SimArgs, scenario: Scenario, px4: Px4Params) -> Result<Backend> {
        let sitl = Sitl::new(
            scenario,
            args.seed,
            SitlOptions {
                px4,
                ..SitlOptions::default()
            },
        );
        let opts = ServeOptions {
            instance: args.instance as u16,
            gcs_port: args.gcs_port,
            lidar_link: args.lidar_link.clone(),
        };
        let server = Server::bind(opts.clone())?;
        Ok(Backend::StandIn {
            sitl: Box::new(sitl),
            server: Box::new(server),
            opts,
        })
    }

    /// The real PX4 in a private network namespace (or, where that is not permitted or
    /// `--no-netns`, on the instance's own ports), the world following SIH.
    fn px4(
        args: &SimArgs,
        scenario: Scenario,
        out: &Path,
        extra: &[(&str, &str)],
        pilot: Option<Pilot>,
    ) -> Result<Backend> {
        let bundle = relax::sim::firmware::locate(args.px4_dir.as_deref())?;
        let mut params = params_from_file(FIRMWARE_PARAMS)
            .map_err(|e| anyhow::anyhow!("firmware-config/px4-companion-telem2.params: {e}"))?;
        params.extend(extra.iter().map(|(n, v)| (n.to_string(), v.to_string())));
        for p in &args.px4_params {
            let (n, v) = p
                .split_once('=')
                .filter(|(n, v)| !n.is_empty() && v.parse::<f64>().is_ok())
                .with_context(|| format!("--px4-param {p:?}: expected NAME=NUMBER"))?;
            params.push((n.to_string(), v.to_string()));
        }
        // The scenario's speed limit is PX4's (the stand-in flies with the same).
        params.push((
            "MPC_XY_VEL_MAX".into(),
            format!("{}", scenario.vehicle.max_speed),
        ));
        let relay = args.serve.then_some(args.instance as u16);
        let outer = OuterSockets::bind(args.gcs_port, relay.filter(|_| !args.no_netns))?;
        let isolated = if args.no_netns {
            false
        } else {
            match relax::sim::netns::isolate() {
                Ok(()) => true,
                Err(e) => {
                    eprintln!(
                        "relax sim: {e}; PX4 runs on instance {}'s own ports instead",
                        args.instance
                    );
                    false
                }
            }
        };
        // The instance is the run's own even inside a namespace: PX4 takes a lock per instance
        // in /tmp, which namespaces do not separate.
        let ports = FirmwarePorts {
            px4_instance: args.instance,
            gcs_port: args.gcs_port,
            companion_relay: relay.filter(|_| isolated),
        };
        let outer = if isolated || relay.is_none() {
            outer
        } else {
            // Not isolated: a companion reaches PX4's own ports directly, no relay.
            OuterSockets::bind(args.gcs_port, None)?
        };
        let run_dir = out.join(format!("px4-{}-seed{}", scenario.name, args.seed));
        let _ = std::fs::remove_dir_all(&run_dir);
        let px4 = Px4Process::start(&Px4Options {
            bundle,
            instance: ports.px4_instance,
            run_dir,
            params,
            home: None,
        })?;
        let mut env = Surroundings::new(
            scenario,
            args.seed,
            Default::default(),
            relax::sim::sitl::LIDAR_SALT,
        );
        if let Some(s) = args.lidar_fail_after {
            env.lidar_fails_after_arming(s);
        }
        let mut fw = FirmwareSitl::new(env, &ports, outer, args.lidar_link.as_deref())?;
        if let Some(p) = pilot {
            // The pilot flies on PX4's GCS link from inside the simulator's loop.
            fw = fw.with_pilot(p);
        }
        let mut px4 = px4;
        fw.wait_for_px4(&mut px4, Duration::from_secs(60))?;
        println!(
            "relax sim: PX4 v1.16 SITL up ({}; run folder {})",
            if isolated {
                "private network namespace".to_string()
            } else {
                format!("instance {}", ports.px4_instance)
            },
            px4.console_log()
                .parent()
                .map_or(String::new(), |p| p.display().to_string())
        );
        Ok(Backend::Px4 {
            fw: Box::new(fw),
            px4,
            ports,
        })
    }

    fn lidar_path(&self) -> PathBuf {
        match self {
            Backend::StandIn { server, .. } => server.lidar_path().to_path_buf(),
            Backend::Px4 { fw, .. } => fw.lidar_path().to_path_buf(),
        }
    }

    /// Where the companion listens for PX4's companion link.
    fn companion_port(&self) -> u16 {
        match self {
            Backend::StandIn { opts, .. } => opts.companion_port(),
            Backend::Px4 { ports, .. } => ports.companion_port(),
        }
    }

    fn view(&self) -> &dyn SimView {
        match self {
            Backend::StandIn { sitl, .. } => &**sitl,
            Backend::Px4 { fw, .. } => &**fw,
        }
    }

    fn run(
        &mut self,
        stop: Arc<AtomicBool>,
        every: Duration,
        on_event: impl FnMut(ServeEvent<'_>),
        done: impl FnMut(&dyn SimView) -> bool,
    ) {
        match self {
            Backend::StandIn { sitl, server, .. } => server.run(sitl, stop, every, on_event, done),
            Backend::Px4 { fw, .. } => fw.run(stop, every, on_event, done),
        }
    }

    /// SIH truth messages per second so far (the stand-in's truth is its own physics).
    fn truth_hz(&self) -> Option<f64> {
        match self {
            Backend::StandIn { .. } => None,
            Backend::Px4 { fw, .. } => {
                let t = fw.now().as_secs_f64();
                (t > 0.0).then(|| (fw.truth_count() as f64 / t * 10.0).round() / 10.0)
            }
        }
    }

    /// Stops PX4 (its ULog is closed) and names the ULog.
    fn finish(&mut self) -> Option<PathBuf> {
        match self {
            Backend::StandIn { .. } => None,
            Backend::Px4 { px4, .. } => {
                px4.stop();
                px4.ulogs().pop()
            }
        }
    }
}

fn relaxd_path() -> Result<PathBuf> {
    let exe = std::env::current_exe().context("cannot find this executable's path")?;
    let dir = exe.parent().context("executable has no parent directory")?;
    let p = dir.join("relaxd");
    if !p.exists() {
        bail!(
            "relaxd not found at {} (build it with `cargo build --release --bins`)",
            p.display()
        );
    }
    Ok(p)
}

fn write_png(
    out_dir: &Path,
    sitl_world: &relax::sim::world::World,
    sc: &Scenario,
    track: &[[f64; 2]],
    report: &MissionReport,
) -> Result<PathBuf> {
    std::fs::create_dir_all(out_dir)
        .with_context(|| format!("cannot create output folder {}", out_dir.display()))?;
    let png = out_dir.join(format!("sim-{}-seed{}.png", report.scenario, report.seed));
    let view = relax::sim::render::RenderView {
        track: track.to_vec(),
        collisions: report.collisions.iter().map(|c| c.at).collect(),
        title: Some(format!(
            "{} seed {}: {} in {:.0} s, {:.0} m flown",
            report.scenario, report.seed, report.outcome, report.time_s, report.path_m
        )),
        ..relax::sim::render::RenderView::for_scenario(sc)
    };
    relax::sim::render::render_png(&png, sitl_world, &view)
        .with_context(|| format!("cannot write {}", png.display()))?;
    Ok(png)
}

fn print_result(report: &MissionReport, png: &Path, extra: serde_json::Value, json: bool) {
    println!("{}", report.summary());
    if json {
        let mut v = serde_json::json!({
            "scenario": report.scenario,
            "seed": report.seed,
            "outcome": report.outcome.to_string(),
            "collisions": report.collisions.len(),
            "time_s": (report.time_s * 10.0).round() / 10.0,
            "path_m": (report.path_m * 10.0).round() / 10.0,
            "touchdown_m": report.touchdown_m.map(|d| (d * 100.0).round() / 100.0),
            "png": png.display().to_string(),
        });
        if let (Some(v), serde_json::Value::Object(more)) = (v.as_object_mut(), extra) {
            v.extend(more);
        }
        if let Err(e) = emit_json(&v) {
            eprintln!("relax sim: cannot write the JSON result: {e:#}");
        }
    }
}

/// `--circuit`: judged at once (the survey reads it again when it flies).
fn circuit_arg(text: &str) -> std::result::Result<String, String> {
    let mut n = 0;
    for w in text.split(';').map(str::trim).filter(|w| !w.is_empty()) {
        relax::config::parse_xy(w)?;
        n += 1;
    }
    if n == 0 {
        return Err("no waypoints: expected \"X,Y;X,Y;...\"".into());
    }
    Ok(text.to_string())
}

/// `--px4-param`: NAME=NUMBER.
fn px4_param_arg(text: &str) -> std::result::Result<String, String> {
    match text.split_once('=') {
        Some((n, v)) if !n.is_empty() && v.trim().parse::<f64>().is_ok() => Ok(text.to_string()),
        _ => Err("expected NAME=NUMBER".into()),
    }
}

/// Refuses the flag combinations that would be ignored or cannot fly and that clap's own
/// rules cannot express (they depend on a value); each message names both flags.
fn check_flags(args: &SimArgs) -> Result<()> {
    let px4 = args.autopilot == Autopilot::Px4;
    // Not clap's `requires`: it holds a required flag that conflicts with another present one
    // as given, so `--circuit` with `--lockstep` would pass.
    if args.circuit.is_some() && !args.survey {
        return Err(usage(
            "--circuit is the survey's circuit: give --survey too",
        ));
    }
    if args.lockstep && px4 {
        return Err(usage(
            "--lockstep flies the stand-in only: the real PX4 runs in real time (drop --lockstep or --autopilot px4)",
        ));
    }
    if px4 && args.instance > 9 {
        return Err(usage(format!(
            "--instance {} with --autopilot px4: PX4 SITL instances are 0-9",
            args.instance
        )));
    }
    if !px4 && (args.px4_dir.is_some() || !args.px4_params.is_empty() || args.no_netns) {
        return Err(usage(
            "--px4-dir, --px4-param and --no-netns are for --autopilot px4",
        ));
    }
    if args.survey && !px4 && args.lidar_fail_after.is_some() {
        return Err(usage(
            "--lidar-fail-after with --survey needs --autopilot px4 (the stand-in's survey has no lidar fault)",
        ));
    }
    Ok(())
}

/// `relax sim`.
pub fn sim(mut args: SimArgs, json: bool) -> Result<ExitCode> {
    args.json = json;
    check_flags(&args)?;
    let scenario = load_scenario(&args.scenario)?;
    if args.lockstep {
        let cfg = load_config(&args.config)?;
        let policy = Flight::policy_from_config(&cfg)?;
        let planner = if args.no_plan {
            None
        } else {
            Some(survey_planner(&scenario, &cfg)?)
        };
        let record = args
            .record
            .as_ref()
            .map(|p| relax::recorder::RecorderOptions {
                target: relax::recorder::Target::from_path(p),
                ..relax::recorder::RecorderOptions::from_config(
                    &cfg.recorder,
                    relax::recorder::SinkMode::Lossless,
                )
            });
        let run = run_mission(
            scenario.clone(),
            args.seed,
            cfg,
            policy,
            planner,
            &LockstepOptions {
                record,
                ..LockstepOptions::default()
            },
        );
        match &run.recording {
            Some(Ok(s)) => {
                for f in &s.files {
                    println!("recording: {}", f.display());
                }
                println!(
                    "recording: {} records, {:.2} MB, {} dropped",
                    s.records,
                    s.bytes as f64 / 1e6,
                    s.dropped
                );
            }
            Some(Err(e)) => bail!("{e}"),
            None => {}
        }
        for (t, n) in &run.notes {
            println!("[{t:7.2}s] {n}");
        }
        let world = scenario.world(args.seed);
        let png = write_png(&args.out, &world, &scenario, &run.track, &run.report)?;
        print_result(&run.report, &png, serde_json::json!({}), args.json);
        return Ok(exit_for(run.report.outcome));
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let out = std::fs::canonicalize(&args.out)
        .with_context(|| format!("cannot resolve {}", args.out.display()))?;
    if args.survey {
        return sim_survey(&args, scenario, &out);
    }
    if args.serve {
        return serve(&args, scenario, &out);
    }
    sim_mission(&args, scenario, &out)
}

fn serve(args: &SimArgs, scenario: Scenario, out: &Path) -> Result<ExitCode> {
    let mut backend = match args.autopilot {
        Autopilot::Standin => Backend::stand_in(args, scenario.clone(), Px4Params::default())?,
        Autopilot::Px4 => Backend::px4(args, scenario.clone(), out, &[], None)?,
    };
    println!("lidar: {}", backend.lidar_path().display());
    let n = args.instance as u16;
    let companion = match &backend {
        Backend::Px4 {
            ports:
                FirmwarePorts {
                    companion_relay: None,
                    px4_instance,
                    ..
                },
            ..
        } => {
            let i = *px4_instance as u16;
            println!(
                "mavlink onboard: PX4's own, udp 0.0.0.0:{} -> 127.0.0.1:{}",
                14580 + i,
                14540 + i
            );
            14540 + i
        }
        _ => {
            println!(
                "mavlink onboard: udp 0.0.0.0:{} -> 127.0.0.1:{}",
                14580 + n,
                14540 + n
            );
            14540 + n
        }
    };
    println!("mavlink gcs: -> 127.0.0.1:{}", args.gcs_port);
    // relaxd's defaults are the Pi's wiring (serial:/dev/serial0, /dev/rplidar): name both.
    println!(
        "relaxd: relaxd --serial {} --mavlink udpin:127.0.0.1:{companion}",
        backend.lidar_path().display()
    );
    let t = backend.view().surroundings().target_local();
    println!(
        "target (local ENU): {:.2},{:.2} altitude {:.1}",
        t[0], t[1], scenario.altitude
    );
    if args.json {
        emit_json(&serde_json::json!({
            "lidar": backend.lidar_path().display().to_string(),
            "companion_port": companion,
            "gcs_port": args.gcs_port,
            "relaxd": [
                "--serial", backend.lidar_path().display().to_string(),
                "--mavlink", format!("udpin:127.0.0.1:{companion}"),
            ],
            "target_local": [t[0], t[1]],
            "altitude_m": scenario.altitude,
        }))?;
    }
    use std::io::Write;
    std::io::stdout().flush().ok();
    let stop = Arc::new(AtomicBool::new(false));
    signal_flag(stop.clone());
    backend.run(stop, Duration::from_secs(5), |_| {}, |_| false);
    if let Some(u) = backend.finish() {
        println!("PX4 ULog: {}", u.display());
    }
    Ok(ExitCode::SUCCESS)
}

/// relaxd as the simulator's child: the lidar on `lidar`, MAVLink on `companion_port`, text
/// logs into `log_path`; the caller adds the mission's arguments.
fn relaxd_command(
    lidar: &Path,
    companion_port: u16,
    log_path: &Path,
    record: Option<&Path>,
) -> Result<Command> {
    let log = std::fs::File::create(log_path)
        .with_context(|| format!("cannot create {}", log_path.display()))?;
    let mut cmd = Command::new(relaxd_path()?);
    cmd.arg("--serial")
        .arg(lidar)
        .arg("--mavlink")
        .arg(format!("udpin:127.0.0.1:{companion_port}"))
        .arg("--log")
        .arg("text")
        .arg("--record")
        .arg(record.unwrap_or(Path::new("off")))
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", "info,relax=debug");
    }
    relax::sim::firmware::die_with_parent(&mut cmd);
    Ok(cmd)
}

/// PX4's estimate against the truth over the flight: RMS and largest error while airborne.
#[derive(Default)]
struct EstimateErrors {
    squares: f64,
    max: f64,
    n: usize,
}

impl EstimateErrors {
    fn sample(&mut self, s: &dyn SimView) {
        let Some(e) = s.px4_estimate() else {
            return;
        };
        let truth = s.true_pose();
        // Airborne only: on the ground, before and after, the estimate's error means nothing.
        let env = s.surroundings();
        if !s.armed() || env.position_world().z < 0.5 {
            return;
        }
        let err = (e.x - truth.x).hypot(e.y - truth.y);
        self.squares += err * err;
        self.max = self.max.max(err);
        self.n += 1;
    }

    fn json(&self) -> serde_json::Value {
        if self.n == 0 {
            return serde_json::Value::Null;
        }
        serde_json::json!({
            "rms_m": ((self.squares / self.n as f64).sqrt() * 1000.0).round() / 1000.0,
            "max_m": (self.max * 1000.0).round() / 1000.0,
            "samples": self.n,
        })
    }
}

fn sim_mission(args: &SimArgs, mut scenario: Scenario, out: &Path) -> Result<ExitCode> {
    let mut config = args.config.clone();
    let mut stand_in_params = Px4Params::default();
    let mut extra: Vec<(&str, &str)> = Vec::new();
    let mut map_args: Option<(PathBuf, [f64; 2])> = None;
    if args.gps_denied {
        if args.config.is_some() || args.no_plan {
            bail!("--gps-denied writes relaxd's configuration itself: drop --config and --no-plan");
        }
        let (sc, mut cfg, opts) = relax::sim::survey::arena_localization(Px4Params::default());
        scenario = sc;
        let yaml = out.join("survey-arena-localization.yaml");
        let map = opts
            .localization_map
            .context("the localization flight has a map")?;
        relax::mapping::map_file::save_map(&yaml, &map)?;
        cfg.planning.map = Some(yaml);
        let path = out.join("relaxd-gps-denied.toml");
        std::fs::write(&path, toml::to_string(&cfg)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        config = Some(path);
        stand_in_params = relax::sim::survey::gps_denied();
        extra.extend(GPS_DENIED_PARAMS);
    } else if !args.no_plan {
        let yaml = out.join(format!("survey-{}.yaml", scenario.name));
        relax::mapping::map_file::save_map(&yaml, &relax::sim::survey::survey_map(&scenario, 0.1))?;
        map_args = Some((yaml, [-scenario.start.x, -scenario.start.y]));
    }
    let mut backend = match args.autopilot {
        Autopilot::Standin => {
            let mut b = Backend::stand_in(args, scenario.clone(), stand_in_params)?;
            if let (Backend::StandIn { sitl, .. }, Some(s)) = (&mut b, args.lidar_fail_after) {
                sitl.lidar_fails_after_arming(s);
            }
            b
        }
        Autopilot::Px4 => Backend::px4(args, scenario.clone(), out, &extra, None)?,
    };
    let log_path = out.join(format!("relaxd-{}-seed{}.log", scenario.name, args.seed));
    let t = backend.view().surroundings().target_local();
    let mut cmd = relaxd_command(
        &backend.lidar_path(),
        backend.companion_port(),
        &log_path,
        args.record.as_deref(),
    )?;
    cmd.arg(format!("--target={:.3},{:.3}", t[0], t[1]))
        .arg("--start")
        .arg(args.start.as_str())
        .arg("--altitude")
        .arg(format!("{}", scenario.altitude))
        .arg("--time-limit")
        .arg(format!("{}", scenario.time_limit_s));
    if let Some(c) = &config {
        cmd.arg("--config").arg(c);
    }
    if let Some((yaml, origin)) = &map_args {
        cmd.arg("--map")
            .arg(yaml)
            .arg(format!("--map-origin={},{}", origin[0], origin[1]));
    }
    let mut child = Daemon::spawn(&mut cmd)?;
    println!(
        "relax sim: {} seed {}, relaxd pid {} (log {})",
        scenario.name,
        args.seed,
        child.id(),
        log_path.display()
    );
    let limit = scenario.time_limit_s + 60.0;
    let mut end_at: Option<f64> = None;
    let mut daemon_exit = None;
    let mut errors = EstimateErrors::default();
    backend.run(
        Arc::new(AtomicBool::new(false)),
        Duration::from_secs(5),
        |ev| print_serve_event(ev, true),
        |s| {
            let t = s.now().as_secs_f64();
            errors.sample(s);
            if daemon_exit.is_none() {
                daemon_exit = child.try_exit();
            }
            // Over when the vehicle is down and disarmed after a flight (PX4 may still be
            // landing by itself after a failsafe when relaxd has already given up), or when the
            // daemon quit without ever arming, or after a crash.
            let env = s.surroundings();
            let over = (env.flight_over() && !s.armed())
                || (daemon_exit.is_some() && !env.was_armed())
                || !env.collisions().is_empty();
            if end_at.is_none() && over {
                end_at = Some(t + 3.0);
            }
            end_at.is_some_and(|e| t >= e) || t >= limit
        },
    );
    if daemon_exit.is_none() {
        daemon_exit = child.stop(Duration::from_secs(5));
    }
    let usage = child.usage();
    if let Some(u) = &usage {
        println!("{}", u.summary());
    }
    let view = backend.view();
    let report = MissionReport::from_surroundings(
        view.surroundings(),
        view.now(),
        args.seed,
        daemon_exit.map(|s| format!("relaxd exit: {s}")),
    );
    let env = view.surroundings();
    let png = write_png(out, env.world(), &scenario, env.track(), &report)?;
    let estimate = errors.json();
    let truth_hz = backend.truth_hz();
    let ulog = backend.finish();
    if let Some(u) = &ulog {
        println!("PX4 ULog: {}", u.display());
    }
    let recording = args.record.as_deref().and_then(relaxd_recording);
    let recording_mb = recording
        .as_deref()
        .and_then(|r| std::fs::metadata(r).ok())
        .map(|m| m.len() as f64 / 1e6);
    if let Some(r) = &recording {
        match (recording_mb, &usage) {
            (Some(mb), Some(u)) if u.wall_s > 0.0 => println!(
                "recording: {} ({mb:.2} MB, {:.2} MB a minute of relaxd's run)",
                r.display(),
                mb * 60.0 / u.wall_s
            ),
            _ => println!("recording: {}", r.display()),
        }
    }
    let extra = serde_json::json!({
        "recording": recording.map(|r| r.display().to_string()),
        "recording_mb": recording_mb.map(|mb| (mb * 1000.0).round() / 1000.0),
        "autopilot": format!("{:?}", args.autopilot).to_lowercase(),
        "relaxd_exit": daemon_exit.and_then(|s| s.code()),
        "relaxd_usage": usage.map(|u| u.json()),
        "px4_estimate_error": estimate,
        "truth_hz": truth_hz,
        "ulog": ulog.map(|u| u.display().to_string()),
    });
    print_result(&report, &png, extra, args.json);
    Ok(exit_for(report.outcome))
}

/// The recording relaxd made with `--record path`: that file, or the newest in that folder.
fn relaxd_recording(path: &Path) -> Option<PathBuf> {
    match relax::recorder::Target::from_path(path) {
        relax::recorder::Target::File(f) => f.exists().then_some(f),
        relax::recorder::Target::Directory(d) => relax::recorder::files::recordings(&d)
            .ok()?
            .into_iter()
            .rfind(|r| r.part == 1)
            .map(|r| r.path),
    }
}

/// The survey circuit from `--circuit`, or the arena's.
fn survey_circuit(args: &SimArgs, scenario: &Scenario) -> Result<Vec<[f64; 2]>> {
    let waypoints: Vec<[f64; 2]> = match (&args.circuit, scenario.name.as_str()) {
        (Some(c), _) => c
            .split(';')
            .map(str::trim)
            .filter(|w| !w.is_empty())
            .map(|w| relax::config::parse_xy(w).map_err(|e| anyhow::anyhow!("--circuit: {e}")))
            .collect::<Result<_>>()?,
        (None, "arena") => relax::sim::survey::ARENA_PILOT_CIRCUIT.to_vec(),
        (None, other) => {
            return Err(usage(format!(
                "--survey over {other:?}: give the circuit with --circuit \"X,Y;X,Y;...\""
            )));
        }
    };
    if waypoints.is_empty() {
        bail!("--circuit: no waypoints");
    }
    Ok(waypoints)
}

/// `relax sim --survey`: see [`SimArgs::survey`].
fn sim_survey(args: &SimArgs, scenario: Scenario, out: &Path) -> Result<ExitCode> {
    if args.config.is_some() || args.serve {
        bail!(
            "--survey writes relaxd's configuration itself and runs in real time: drop --config and --serve"
        );
    }
    let waypoints = survey_circuit(args, &scenario)?;
    let cfg_path = out.join("relaxd-survey.toml");
    let name = format!("survey-{}-seed{}", scenario.name, args.seed);
    let maps_dir = out
        .display()
        .to_string()
        .replace('\\', "\\\\")
        .replace('"', "\\\"");
    std::fs::write(
        &cfg_path,
        format!(
            "# Written by `relax sim --survey`: mapping mode as a passenger, no mission.\n\
             [mapping]\nenabled = true\nmaps_dir = \"{maps_dir}\"\nname = \"{name}\"\n\n\
             [mapping.slam]\nresolution_m = 0.05\n"
        ),
    )
    .with_context(|| format!("cannot write {}", cfg_path.display()))?;

    let plan = PilotPlan {
        waypoints,
        altitude_m: scenario.altitude,
        // PX4's system id is its instance plus one (the stand-in's is always 1).
        target_system: match args.autopilot {
            Autopilot::Standin => 1,
            Autopilot::Px4 => args.instance + 1,
        },
        sticks: match args.autopilot {
            Autopilot::Standin => StickCurve::default(),
            // Full stick is PX4's min(MPC_VEL_MANUAL, MPC_XY_VEL_MAX): the shipped file's cap.
            Autopilot::Px4 => StickCurve {
                full_speed_m_s: firmware_param("MPC_XY_VEL_MAX")
                    .unwrap_or(StickCurve::default().full_speed_m_s),
                ..StickCurve::default()
            },
        },
        ..PilotPlan::default()
    };
    let limit = scenario.time_limit_s.max(60.0) + 120.0;
    let mut backend = match args.autopilot {
        Autopilot::Standin => Backend::stand_in(args, scenario.clone(), Px4Params::default())?,
        Autopilot::Px4 => Backend::px4(
            args,
            scenario.clone(),
            out,
            &[],
            Some(Pilot::new(plan.clone())),
        )?,
    };
    let log_path = out.join(format!("relaxd-{name}.log"));
    let mut cmd = relaxd_command(
        &backend.lidar_path(),
        backend.companion_port(),
        &log_path,
        args.record.as_deref(),
    )?;
    cmd.arg("--config").arg(&cfg_path);
    let mut child = Daemon::spawn(&mut cmd)?;
    println!(
        "relax sim --survey: {} seed {}, {} waypoints, relaxd pid {} (log {})",
        scenario.name,
        args.seed,
        plan.waypoints.len(),
        child.id(),
        log_path.display()
    );

    // With the stand-in the pilot is a ground station of its own on the GCS port.
    let pilot_stop = Arc::new(AtomicBool::new(false));
    let pilot_done = Arc::new(AtomicBool::new(false));
    let pilot_thread = match &backend {
        Backend::StandIn { opts, .. } => {
            let (stop, done) = (pilot_stop.clone(), pilot_done.clone());
            let bind: std::net::SocketAddr = ([127, 0, 0, 1], opts.gcs_port).into();
            let to: std::net::SocketAddr = ([127, 0, 0, 1], opts.gcs_bind_port()).into();
            let plan = plan.clone();
            Some(std::thread::spawn(move || {
                let r = relax::sim::pilot_udp::fly_over_udp(
                    plan,
                    bind,
                    to,
                    stop,
                    Duration::from_secs_f64(limit),
                );
                done.store(true, Ordering::Relaxed);
                r
            }))
        }
        Backend::Px4 { .. } => None,
    };
    let mut end_at: Option<f64> = None;
    let mut early_exit = None;
    // Ground truth every 20 ms (PX4's local frame, as relaxd's trajectory is), for the ATE.
    let mut truth: Vec<(relax::time::Timestamp, relax::msg::Pose2)> = Vec::new();
    let pilot_finished = pilot_done.clone();
    backend.run(
        Arc::new(AtomicBool::new(false)),
        Duration::from_secs(10),
        |ev| print_serve_event(ev, false),
        |s| {
            let t = s.now().as_secs_f64();
            if truth
                .last()
                .is_none_or(|(at, _)| s.now().as_micros() >= at.as_micros() + 20_000)
            {
                truth.push((s.now(), s.true_pose()));
            }
            // relaxd gone before the flight is over: nothing will map it, stop now.
            if early_exit.is_none() {
                early_exit = child.try_exit();
            }
            let pilot_over = pilot_finished.load(Ordering::Relaxed) || s.pilot_finished();
            let over = (pilot_over && !s.armed())
                || !s.surroundings().collisions().is_empty()
                || early_exit.is_some();
            if end_at.is_none() && over {
                // relaxd saves on the disarm it sees; give it time to write.
                end_at = Some(t + 3.0);
            }
            end_at.is_some_and(|e| t >= e) || t >= limit
        },
    );
    pilot_stop.store(true, Ordering::Relaxed);
    let (phase, notes) = match (pilot_thread, &backend) {
        (Some(th), _) => {
            let flown = th
                .join()
                .map_err(|_| anyhow::anyhow!("the pilot thread panicked"))?
                .context("pilot")?;
            (flown.phase, flown.notes)
        }
        (None, Backend::Px4 { fw, .. }) => fw.pilot_outcome(),
        (None, Backend::StandIn { .. }) => (PilotPhase::Aborted("no pilot".into()), Vec::new()),
    };
    for (t, n) in &notes {
        println!("  pilot [{t:6.1}s] {n}");
    }
    if let Some(st) = early_exit {
        let log = std::fs::read_to_string(&log_path).unwrap_or_default();
        let tail: Vec<&str> = log.lines().rev().take(5).collect();
        bail!(
            "relaxd exited during the survey ({st}); the last lines of {}:\n{}",
            log_path.display(),
            tail.into_iter().rev().collect::<Vec<_>>().join("\n")
        );
    }
    // SIGTERM: relaxd saves once more and exits.
    let daemon_exit = child.stop(Duration::from_secs(10));
    if let Some(u) = child.usage() {
        println!("{}", u.summary());
    }
    let env = backend.view().surroundings();
    let yaml = out.join(format!("{name}.yaml"));
    let map = relax::mapping::map_file::load_map(&yaml)
        .with_context(|| format!("relaxd's survey map (relaxd log: {})", log_path.display()))?;
    let score =
        relax::sim::survey::score_map(env.world(), &map, [scenario.start.x, scenario.start.y], 0.1);
    // relaxd stamps its trajectory on its own clock, which started before the simulator's: the
    // offset is searched (both count wall time).
    let traj_path = relax::mapping::map_file::trajectory_path(&yaml);
    let estimate: Vec<(relax::time::Timestamp, relax::msg::Pose2)> =
        relax::mapping::map_file::load_trajectory(&traj_path)?
            .into_iter()
            .map(|(t, p)| (relax::time::Timestamp::from_secs_f64(t.max(0.0)), p))
            .collect();
    let ate = relax::sim::survey::ate_unsynchronised(&truth, &estimate, (-10_000_000, 10_000_000));
    // The truth beside it, in the same format (the simulator's clock), for the user's own analysis.
    let truth_path = out.join(format!("{name}.truth.csv"));
    relax::mapping::map_file::save_trajectory(
        &truth_path,
        truth.iter().map(|(t, p)| (t.as_secs_f64(), *p)),
    )?;
    // The map in the frame that lays the trajectory onto the truth: its shape, whatever heading
    // PX4's estimator gave the frame (the real PX4's magnetometer heading is degrees off).
    let score_aligned = ate.map(|a| {
        relax::sim::survey::score_map_in_frame(
            env.world(),
            &map,
            [scenario.start.x, scenario.start.y],
            a.frame(),
            0.1,
        )
    });
    let collisions = env.collisions().len();
    let ok = phase == PilotPhase::Done && collisions == 0;
    match &ate {
        Some(a) => println!(
            "survey: trajectory {} ({} poses): ATE {:.3} m, {:.3} m after rigid alignment (frame turned {:.2} deg; clock offset found {:.3} s)",
            traj_path.display(),
            a.poses,
            a.ate_m,
            a.ate_aligned_m,
            a.frame_yaw_deg,
            a.offset_us as f64 * 1e-6
        ),
        None => println!(
            "survey: trajectory {} ({} poses) does not overlap the flight: no ATE",
            traj_path.display(),
            estimate.len()
        ),
    }
    println!(
        "survey: pilot {:?}, {} collision(s), relaxd {}; map {} ({} x {} at {} m): precision {:.3}, recall {:.3} ({} occupied, {} observed surface cells)",
        phase,
        collisions,
        daemon_exit.map_or("still running".to_string(), |s| s.to_string()),
        yaml.display(),
        map.width,
        map.height,
        map.resolution,
        score.precision,
        score.recall,
        score.occupied_cells,
        score.observed_surface_cells
    );
    if let Some(a) = &score_aligned {
        println!(
            "survey: map in the trajectory's aligned frame: precision {:.3}, recall {:.3}",
            a.precision, a.recall
        );
    }
    let ulog = backend.finish();
    if let Some(u) = &ulog {
        println!("PX4 ULog: {}", u.display());
    }
    if args.json {
        let v = serde_json::json!({
            "scenario": scenario.name,
            "seed": args.seed,
            "autopilot": format!("{:?}", args.autopilot).to_lowercase(),
            "pilot": format!("{phase:?}"),
            "collisions": collisions,
            "relaxd_exit": daemon_exit.and_then(|s| s.code()),
            "relaxd_usage": child.usage().map(|u| u.json()),
            "map": yaml.display().to_string(),
            "map_score": score,
            "map_score_aligned": score_aligned,
            "trajectory": traj_path.display().to_string(),
            "ate": ate,
            "ulog": ulog.map(|u| u.display().to_string()),
        });
        emit_json(&v)?;
    }
    Ok(ExitCode::from(if ok {
        exit::OK
    } else if collisions > 0 {
        exit::COLLIDED
    } else {
        exit::NOT_FLOWN
    }))
}

/// The simulator's progress line (with the distance to the target when a mission flies) and
/// the status texts of relaxd and of the autopilot, as `relax sim` prints them.
fn print_serve_event(ev: ServeEvent<'_>, to_target: bool) {
    match ev {
        ServeEvent::Progress(s) => {
            let env = s.surroundings();
            let p = env.position_world();
            let target = if to_target {
                format!(" to target {:5.1} m", env.distance_to_target())
            } else {
                String::new()
            };
            println!(
                "[{:6.1}s] pos ({:6.1}, {:6.1}, {:4.1}){target}{}",
                s.now().as_secs_f64(),
                p.x,
                p.y,
                p.z,
                if s.armed() { ", armed" } else { "" }
            );
        }
        ServeEvent::CompanionText(t) => println!("  relaxd: {t}"),
        ServeEvent::AutopilotText(t) => println!("  PX4: {}", t.trim_end()),
    }
}

/// Sets `flag` on SIGINT or SIGTERM (they end `--serve` cleanly).
fn signal_flag(flag: Arc<AtomicBool>) {
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build();
        if let Ok(rt) = rt {
            rt.block_on(async {
                use tokio::signal::unix::{SignalKind, signal};
                if let Ok(mut term) = signal(SignalKind::terminate()) {
                    tokio::select! {
                        _ = term.recv() => {}
                        _ = tokio::signal::ctrl_c() => {}
                    }
                } else {
                    let _ = tokio::signal::ctrl_c().await;
                }
            });
        }
        flag.store(true, Ordering::Relaxed);
    });
}

fn exit_for(o: SimOutcome) -> ExitCode {
    ExitCode::from(match o {
        SimOutcome::Reached => exit::OK,
        SimOutcome::Collided => exit::COLLIDED,
        SimOutcome::Timeout => exit::TIMEOUT,
        SimOutcome::Missed => exit::MISSED,
    })
}
