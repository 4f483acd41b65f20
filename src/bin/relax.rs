//! `relax`: the bench tool: simulate, evaluate, benchmark (and later map, plan, train).
//! Argument parsing and printing only; the work is in the library.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use relax::config::{Config, parse_xy};
use relax::flight::Flight;
use relax::route::RoutePlanner;
use relax::sim::lockstep::{LockstepOptions, run_mission};
use relax::sim::report::{MissionReport, SimOutcome};
use relax::sim::scenario::Scenario;
use relax::sim::server::{ServeEvent, ServeOptions, Server};
use relax::sim::sitl::{Sitl, SitlOptions};
use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

#[path = "relax/eval.rs"]
mod eval;
#[path = "relax/train.rs"]
mod train;

#[derive(Parser, Debug)]
#[command(
    version,
    about = "relax bench tool: SITL missions, evaluation and benchmarks"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Fly a mission in the SITL: the simulator plus `relaxd` as a child process, over a
    /// pseudo-terminal (lidar) and UDP (MAVLink), in real time.
    Sim(SimArgs),
    /// Lockstep episodes (simulated time, no sockets), one row per policy, as a table.
    Eval(eval::EvalArgs),
    /// Plan a path on a saved map (ROS map_server YAML + PGM): waypoints as JSON and CSV, and a
    /// PNG of the map, its inflation and the path.
    Plan(PlanArgs),
    /// Build a map from a recorded laser log (CARMEN .clf or .clf.bz2): PGM + YAML, PNG and the
    /// trajectory (one pose per scan).
    Map(MapArgs),
    /// Train the re-planner's Q-network (D3QN or DQN) in the lockstep environment.
    Train(train::TrainArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
}

#[derive(clap::Args, Debug)]
struct SimArgs {
    /// Scenario: a built-in name (empty, arena, farm, train, finetune) or a path to a scenario TOML.
    #[arg(long, default_value = "farm")]
    scenario: String,
    /// Seed for the random obstacles and the sensor noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Run the SITL alone for an external relaxd or script; print its pty path and UDP ports.
    #[arg(long)]
    serve: bool,
    /// PX4 SITL instance number (shifts the UDP ports, for several SITLs on one machine).
    #[arg(long, default_value_t = 0)]
    instance: u16,
    /// Port the ground-station link sends to (PX4: 14550).
    #[arg(long, default_value_t = 14550)]
    gcs_port: u16,
    /// Fly in simulated time in-process (no child process, no sockets) instead of real time.
    #[arg(long)]
    lockstep: bool,
    /// Config file handed to relaxd.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where to write the PNG and the daemon log.
    #[arg(long, default_value = "out")]
    out: PathBuf,
    /// Print the result as one JSON object on the last stdout line.
    #[arg(long)]
    json: bool,
    /// Fly straight for the target instead of along the path planned on the survey map.
    #[arg(long)]
    no_plan: bool,
    /// With --serve: also create this symlink to the lidar's pseudo-terminal.
    #[arg(long)]
    lidar_link: Option<PathBuf>,
    /// The SITL survey in real time: a scripted pilot flies a circuit by stick in Position mode
    /// on the ground-station port (`--gcs-port`), relaxd maps it as a passenger (mapping mode,
    /// 0.05 m cells, saved on disarm into `--out`), and the SITL's ground truth scores the saved
    /// map. Not with `--config`, `--lockstep` or `--serve`.
    #[arg(long)]
    survey: bool,
    /// The survey circuit, "X,Y;X,Y;..." in metres from the takeoff point (ENU); default: the
    /// arena's circuit (other scenarios need one).
    #[arg(long)]
    circuit: Option<String>,
    /// Who starts relaxd's mission: auto (relaxd arms by itself, the simulator's default),
    /// pilot or command (a script of yours is the pilot or the ground station).
    #[arg(long, value_enum, default_value_t = SimStart::Auto)]
    start: SimStart,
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

#[derive(clap::Args, Debug)]
struct PlanArgs {
    /// The map's YAML file.
    #[arg(long)]
    map: PathBuf,
    /// Start "X,Y" in the map frame, metres.
    #[arg(long, value_parser = parse_xy)]
    from: [f64; 2],
    /// Goal "X,Y" in the map frame, metres.
    #[arg(long, value_parser = parse_xy)]
    to: [f64; 2],
    /// Planner: rrt, rrt-connect, rrt-star, astar, dijkstra, theta-star.
    #[arg(long, default_value = "rrt-connect")]
    planner: String,
    /// Vehicle radius used for inflation, metres.
    #[arg(long, default_value_t = 0.3)]
    radius: f64,
    /// Extra safety margin beyond the radius, metres.
    #[arg(long, default_value_t = 0.2)]
    margin: f64,
    /// Seed of the sampling planners.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output folder (waypoints.json, waypoints.csv, plan.png).
    #[arg(long, default_value = "out")]
    out: PathBuf,
}

#[derive(clap::Args, Debug)]
struct MapArgs {
    /// The laser log: CARMEN .clf, or .clf.bz2 (decompressed with the system's bzip2).
    #[arg(long)]
    log: PathBuf,
    /// Output folder (map.yaml, map.pgm, map.png, trajectory.csv).
    #[arg(long, default_value = "out")]
    out: PathBuf,
}

#[derive(Subcommand, Debug)]
enum BenchCmd {
    /// The mission planners on generated maps (1000 x 1000 cells: rectangles at ~24% and ~41%,
    /// a maze), the shared benchmark maps and the farm's survey map, beside OMPL's published
    /// native timings.
    Plan {
        /// Runs per sampling planner (median reported).
        #[arg(long, default_value_t = 20)]
        seeds: u64,
        /// Maps: comma-separated from rects24, rects41, maze.
        #[arg(long, default_value = "rects24,rects41,maze")]
        maps: String,
        /// Also the shared maps in this folder (skipped if absent).
        #[arg(long, default_value = "../shared/data/maps")]
        shared: PathBuf,
        /// OMPL wheel results (JSON from bench/ompl/run.py) to print beside ours.
        #[arg(long, conflicts_with = "ompl")]
        ompl_json: Option<PathBuf>,
        /// Run the OMPL side too (bench/ompl/run.py on the shared maps; runs
        /// bench/ompl/setup.sh first if .venv-bench is missing) and print it beside ours.
        #[arg(long)]
        ompl: bool,
        /// Runs per OMPL planner and map (default: --seeds).
        #[arg(long)]
        ompl_runs: Option<u64>,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// The mapper on the ACES and Freiburg 079 logs: the Kuemmerle relations metric beside
    /// Cartographer's and Graph Mapping's published figures.
    Slam {
        /// Folder with aces.clf(.bz2), aces.relations, fr079.clf(.bz2), fr079.relations.
        #[arg(long, default_value = "../shared/data/slam")]
        data: PathBuf,
        /// Replay only this many scans per log.
        #[arg(long)]
        max_scans: Option<usize>,
        /// Mapper settings as `SlamOptions` JSON, unset fields at their defaults (tuning
        /// experiments), e.g. '{"loop_closure":{"min_constraint_ratio":0.1}}'.
        #[arg(long)]
        slam: Option<String>,
        /// Fly the lockstep SITL survey with seeds 1..=N and print each and their mean (one
        /// seed is a noisy yardstick: seeds differ by more than most settings do), >= 1.
        #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u64).range(1..))]
        survey_seeds: u64,
        /// Fly the lockstep GPS-denied localization circuit (the arena, PX4 on relax's
        /// ODOMETRY alone) with seeds 1..=N and print how many flew it and PX4's error, >= 1.
        #[arg(long, default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
        loc_seeds: u64,
        /// The SITL lidar's noise salt for both (decimal or 0x hex); the default is the noise
        /// the mapper and localizer were tuned on, another gives fresh noise.
        #[arg(long, value_parser = parse_u64_hex, default_value_t = relax::sim::sitl::LIDAR_SALT)]
        lidar_salt: u64,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// Steps per second of the lockstep RL environment (`relax::rl::env`), one core, against
    /// the 100k steps/s target: a table per beam count, per CPU-second of the
    /// benchmark thread (and wall-clock, for comparison on a busy machine).
    Env {
        /// Beams per revolution, comma-separated (8 shows the cost of everything but the lidar).
        #[arg(long, default_value = "360,36,8")]
        beams: String,
        /// Scenario name or path (the training default).
        #[arg(long, default_value = "train")]
        scenario: String,
        /// Steps per timed run.
        #[arg(long, default_value_t = 50_000)]
        steps: u64,
        /// Timed runs per beam count (best and median reported: the machine may be shared).
        #[arg(long, default_value_t = 5)]
        runs: usize,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
    /// Per-scan decision time of the daemon core (navigator + policy) over lockstep missions,
    /// with the in-flight re-plans off the decision as relaxd runs them: p50/p99 table.
    Decision {
        /// Scenario name or path.
        #[arg(long, default_value = "farm")]
        scenario: String,
        /// Missions to fly.
        #[arg(long, default_value_t = 5)]
        episodes: u64,
        /// JSON output.
        #[arg(long)]
        json: bool,
    },
}

/// A CARMEN log as plain text: `.bz2` files are decompressed with the system's `bzip2` into a
/// temporary file (the library reads plain text only, to keep the daemon free of a codec).
fn plain_log(path: &Path) -> Result<(PathBuf, Option<tempfile_guard::Guard>)> {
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

mod tempfile_guard {
    /// Removes a temporary file when dropped.
    pub struct Guard(pub std::path::PathBuf);
    impl Drop for Guard {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
}

fn plan(args: PlanArgs) -> Result<ExitCode> {
    use relax::planning::{CostGrid, InflateOptions, OccGrid, PlanOptions, plan_on_map};
    let image = relax::mapping::map_file::load_map(&args.map)?;
    let grid = OccGrid::try_from_map(&image)?;
    let opts = PlanOptions {
        seed: args.seed,
        inflate: InflateOptions {
            vehicle_radius_m: args.radius,
            margin_m: args.margin,
            ..InflateOptions::default()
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
    Ok(ExitCode::SUCCESS)
}

fn map(args: MapArgs) -> Result<ExitCode> {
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
    Ok(ExitCode::SUCCESS)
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
        ..relax::sim::render::RenderView::for_scenario(sc)
    };
    relax::sim::render::render_png(&png, sitl_world, &view)
        .with_context(|| format!("cannot write {}", png.display()))?;
    Ok(png)
}

fn print_result(report: &MissionReport, png: &Path, json: bool) {
    println!("{}", report.summary());
    if json {
        let v = serde_json::json!({
            "scenario": report.scenario,
            "seed": report.seed,
            "outcome": report.outcome.to_string(),
            "collisions": report.collisions.len(),
            "time_s": (report.time_s * 10.0).round() / 10.0,
            "path_m": (report.path_m * 10.0).round() / 10.0,
            "touchdown_m": report.touchdown_m.map(|d| (d * 100.0).round() / 100.0),
            "png": png.display().to_string(),
        });
        println!("{v}");
    }
}

fn sim(args: SimArgs) -> Result<ExitCode> {
    let scenario = load_scenario(&args.scenario)?;
    if args.lockstep {
        let cfg = load_config(&args.config)?;
        let policy = Flight::policy_from_config(&cfg)?;
        let planner = if args.no_plan {
            None
        } else {
            Some(survey_planner(&scenario, &cfg)?)
        };
        let run = run_mission(
            scenario.clone(),
            args.seed,
            cfg,
            policy,
            planner,
            &LockstepOptions::default(),
        );
        for (t, n) in &run.notes {
            println!("[{t:7.2}s] {n}");
        }
        let world = scenario.world(args.seed);
        let png = write_png(&args.out, &world, &scenario, &run.track, &run.report)?;
        print_result(&run.report, &png, args.json);
        return Ok(exit_for(run.report.outcome));
    }
    if args.survey {
        return sim_survey(&args, scenario);
    }
    let mut sitl = Sitl::new(scenario.clone(), args.seed, SitlOptions::default());
    let opts = ServeOptions {
        instance: args.instance,
        gcs_port: args.gcs_port,
        lidar_link: args.lidar_link.clone(),
    };
    let mut server = Server::bind(opts.clone())?;
    let stop = Arc::new(AtomicBool::new(false));
    if args.serve {
        println!("lidar: {}", server.lidar_path().display());
        println!(
            "mavlink onboard: udp 0.0.0.0:{} -> 127.0.0.1:{}",
            opts.onboard_bind_port(),
            opts.companion_port()
        );
        println!(
            "mavlink gcs: udp 0.0.0.0:{} -> 127.0.0.1:{}",
            opts.gcs_bind_port(),
            opts.gcs_port
        );
        let t = sitl.target_local();
        println!(
            "target (local ENU): {:.2},{:.2} altitude {:.1}",
            t[0], t[1], scenario.altitude
        );
        use std::io::Write;
        std::io::stdout().flush().ok();
        let s = stop.clone();
        let _ = signal_flag(s);
        server.run(&mut sitl, stop, Duration::from_secs(5), |_| {}, |_| false);
        return Ok(ExitCode::SUCCESS);
    }

    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let log_path = args
        .out
        .join(format!("relaxd-{}-seed{}.log", scenario.name, args.seed));
    let t = sitl.target_local();
    let mut cmd = relaxd_command(&server, &opts, &log_path)?;
    cmd.arg(format!("--target={:.3},{:.3}", t[0], t[1]))
        .arg("--start")
        .arg(args.start.as_str())
        .arg("--altitude")
        .arg(format!("{}", scenario.altitude))
        .arg("--time-limit")
        .arg(format!("{}", scenario.time_limit_s));
    if let Some(c) = &args.config {
        cmd.arg("--config").arg(c);
    }
    if !args.no_plan {
        let yaml = args.out.join(format!("survey-{}.yaml", scenario.name));
        relax::mapping::map_file::save_map(&yaml, &relax::sim::survey::survey_map(&scenario, 0.1))?;
        cmd.arg("--map")
            .arg(&yaml)
            .arg("--map-origin")
            .arg(format!("{},{}", -scenario.start.x, -scenario.start.y));
    }
    let mut child = cmd.spawn().context("cannot start relaxd")?;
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
    server.run(
        &mut sitl,
        stop,
        Duration::from_secs(5),
        |ev| print_serve_event(ev, true),
        |s| {
            let t = s.now().as_secs_f64();
            if daemon_exit.is_none()
                && let Ok(Some(st)) = child.try_wait()
            {
                daemon_exit = Some(st);
            }
            // Over when the vehicle is down and disarmed after a flight (PX4 may still be
            // landing by itself after a failsafe when relaxd has already given up), or when the
            // daemon quit without ever arming, or after a crash.
            let down = !s.px4().armed();
            let over = (s.flight_over() && down)
                || (daemon_exit.is_some() && !s.was_armed())
                || !s.collisions().is_empty();
            if end_at.is_none() && over {
                end_at = Some(t + 3.0);
            }
            end_at.is_some_and(|e| t >= e) || t >= limit
        },
    );
    if daemon_exit.is_none() {
        daemon_exit = stop_child(&mut child, Duration::from_secs(5));
    }
    let report = MissionReport::from_sitl(
        &sitl,
        args.seed,
        daemon_exit.map(|s| format!("relaxd exit: {s}")),
    );
    let png = write_png(&args.out, sitl.world(), &scenario, sitl.track(), &report)?;
    print_result(&report, &png, args.json);
    Ok(exit_for(report.outcome))
}

/// relaxd as the SITL's child: lidar on the server's pty, MAVLink on its onboard link, text
/// logs into `log_path`; the caller adds the mission's arguments.
fn relaxd_command(server: &Server, opts: &ServeOptions, log_path: &Path) -> Result<Command> {
    let log = std::fs::File::create(log_path)
        .with_context(|| format!("cannot create {}", log_path.display()))?;
    let mut cmd = Command::new(relaxd_path()?);
    cmd.arg("--serial")
        .arg(server.lidar_path())
        .arg("--mavlink")
        .arg(format!("udpin:127.0.0.1:{}", opts.companion_port()))
        .arg("--log")
        .arg("text")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", "info,relax=debug");
    }
    Ok(cmd)
}

/// SIGTERM to `child` (relaxd lands if airborne and saves its map), then SIGKILL after `grace`.
fn stop_child(
    child: &mut std::process::Child,
    grace: Duration,
) -> Option<std::process::ExitStatus> {
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(child.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let until = std::time::Instant::now() + grace;
    while std::time::Instant::now() < until {
        if let Ok(Some(st)) = child.try_wait() {
            return Some(st);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = child.kill();
    child.wait().ok()
}

/// `relax sim --survey`: see [`SimArgs::survey`].
fn sim_survey(args: &SimArgs, scenario: Scenario) -> Result<ExitCode> {
    use relax::sim::pilot::{PilotPhase, PilotPlan};
    if args.config.is_some() || args.lockstep || args.serve {
        bail!(
            "--survey writes relaxd's configuration itself and runs in real time: drop --config, --lockstep and --serve"
        );
    }
    let waypoints: Vec<[f64; 2]> = match (&args.circuit, scenario.name.as_str()) {
        (Some(c), _) => c
            .split(';')
            .map(str::trim)
            .filter(|w| !w.is_empty())
            .map(|w| {
                let v: Vec<f64> = w
                    .split(',')
                    .map(|x| x.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .with_context(|| format!("--circuit: waypoint `{w}` is not X,Y"))?;
                match v[..] {
                    [x, y] if x.is_finite() && y.is_finite() => Ok([x, y]),
                    _ => bail!("--circuit: waypoint `{w}` is not X,Y"),
                }
            })
            .collect::<Result<_>>()?,
        (None, "arena") => relax::sim::survey::ARENA_PILOT_CIRCUIT.to_vec(),
        (None, other) => {
            bail!("--survey over {other:?}: give the circuit with --circuit \"X,Y;X,Y;...\"")
        }
    };
    if waypoints.is_empty() {
        bail!("--circuit: no waypoints");
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create output folder {}", args.out.display()))?;
    let out = std::fs::canonicalize(&args.out)
        .with_context(|| format!("cannot resolve {}", args.out.display()))?;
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

    let mut sitl = Sitl::new(scenario.clone(), args.seed, SitlOptions::default());
    let opts = ServeOptions {
        instance: args.instance,
        gcs_port: args.gcs_port,
        lidar_link: None,
    };
    let mut server = Server::bind(opts.clone())?;
    let log_path = out.join(format!("relaxd-{name}.log"));
    let mut cmd = relaxd_command(&server, &opts, &log_path)?;
    cmd.arg("--config").arg(&cfg_path);
    let mut child = cmd.spawn().context("cannot start relaxd")?;
    println!(
        "relax sim --survey: {} seed {}, {} waypoints, relaxd pid {} (log {})",
        scenario.name,
        args.seed,
        waypoints.len(),
        child.id(),
        log_path.display()
    );

    // The pilot, on the ground-station link as a ground station would be.
    let plan = PilotPlan {
        waypoints,
        altitude_m: scenario.altitude,
        ..PilotPlan::default()
    };
    let limit = scenario.time_limit_s.max(60.0) + 120.0;
    let pilot_stop = Arc::new(AtomicBool::new(false));
    let pilot_done = Arc::new(AtomicBool::new(false));
    let pilot = {
        let (stop, done) = (pilot_stop.clone(), pilot_done.clone());
        let bind: std::net::SocketAddr = ([127, 0, 0, 1], opts.gcs_port).into();
        let to: std::net::SocketAddr = ([127, 0, 0, 1], opts.gcs_bind_port()).into();
        std::thread::spawn(move || {
            let r = relax::sim::pilot_udp::fly_over_udp(
                plan,
                bind,
                to,
                stop,
                Duration::from_secs_f64(limit),
            );
            done.store(true, std::sync::atomic::Ordering::Relaxed);
            r
        })
    };
    let mut end_at: Option<f64> = None;
    let mut early_exit = None;
    // Ground truth every 20 ms (PX4's local frame, as relaxd's trajectory is), for the ATE.
    let mut truth: Vec<(relax::time::Timestamp, relax::msg::Pose2)> = Vec::new();
    server.run(
        &mut sitl,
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
            if early_exit.is_none()
                && let Ok(Some(st)) = child.try_wait()
            {
                early_exit = Some(st);
            }
            let over = (pilot_done.load(std::sync::atomic::Ordering::Relaxed) && !s.px4().armed())
                || !s.collisions().is_empty()
                || early_exit.is_some();
            if end_at.is_none() && over {
                // relaxd saves on the disarm it sees; give it time to write.
                end_at = Some(t + 3.0);
            }
            end_at.is_some_and(|e| t >= e) || t >= limit
        },
    );
    pilot_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let flown = pilot
        .join()
        .map_err(|_| anyhow::anyhow!("the pilot thread panicked"))?
        .context("pilot")?;
    for (t, n) in &flown.notes {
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
    let daemon_exit = stop_child(&mut child, Duration::from_secs(10));
    let yaml = out.join(format!("{name}.yaml"));
    let map = relax::mapping::map_file::load_map(&yaml)
        .with_context(|| format!("relaxd's survey map (relaxd log: {})", log_path.display()))?;
    let score = relax::sim::survey::score_map(
        sitl.world(),
        &map,
        [scenario.start.x, scenario.start.y],
        0.1,
    );
    // relaxd stamps its trajectory on its own clock, which started before the SITL's: the
    // offset is searched (both count wall time).
    let traj_path = relax::mapping::map_file::trajectory_path(&yaml);
    let estimate: Vec<(relax::time::Timestamp, relax::msg::Pose2)> =
        relax::mapping::map_file::load_trajectory(&traj_path)?
            .into_iter()
            .map(|(t, p)| (relax::time::Timestamp::from_secs_f64(t.max(0.0)), p))
            .collect();
    let ate = relax::sim::survey::ate_unsynchronised(&truth, &estimate, (-10_000_000, 10_000_000));
    // The truth beside it, in the same format (the SITL's clock), for the user's own analysis.
    let truth_path = out.join(format!("{name}.truth.csv"));
    relax::mapping::map_file::save_trajectory(
        &truth_path,
        truth.iter().map(|(t, p)| (t.as_secs_f64(), *p)),
    )?;
    let ok = flown.phase == PilotPhase::Done && sitl.collisions().is_empty();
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
        flown.phase,
        sitl.collisions().len(),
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
    if args.json {
        let v = serde_json::json!({
            "scenario": scenario.name,
            "seed": args.seed,
            "pilot": format!("{:?}", flown.phase),
            "collisions": sitl.collisions().len(),
            "relaxd_exit": daemon_exit.and_then(|s| s.code()),
            "map": yaml.display().to_string(),
            "map_score": score,
            "trajectory": traj_path.display().to_string(),
            "ate": ate,
        });
        println!("{v}");
    }
    Ok(if ok {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}

/// The SITL's progress line (with the distance to the target when a mission flies) and
/// relaxd's status texts, as `relax sim` prints them.
fn print_serve_event(ev: ServeEvent<'_>, to_target: bool) {
    match ev {
        ServeEvent::Progress(s) => {
            let p = s.position_world();
            let target = if to_target {
                format!(" to target {:5.1} m", s.distance_to_target())
            } else {
                String::new()
            };
            println!(
                "[{:6.1}s] pos ({:6.1}, {:6.1}, {:4.1}){target}{}",
                s.now().as_secs_f64(),
                p.x,
                p.y,
                p.z,
                if s.px4().armed() { ", armed" } else { "" }
            );
        }
        ServeEvent::CompanionText(t) => println!("  relaxd: {t}"),
    }
}

fn signal_flag(flag: Arc<AtomicBool>) -> Result<()> {
    // SIGINT/SIGTERM end --serve cleanly.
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
        flag.store(true, std::sync::atomic::Ordering::Relaxed);
    });
    Ok(())
}

fn exit_for(o: SimOutcome) -> ExitCode {
    match o {
        SimOutcome::Reached => ExitCode::SUCCESS,
        SimOutcome::Collided => ExitCode::from(3),
        SimOutcome::Timeout => ExitCode::from(4),
        SimOutcome::Missed => ExitCode::from(5),
    }
}

fn percentile(sorted: &[u64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i] as f64
}

/// The target for the RL environment, steps per second on one core.
const ENV_TARGET_STEPS_PER_S: f64 = 100_000.0;

/// This thread's CPU time so far, seconds (Linux `schedstat`), if the kernel tells: on a
/// shared machine steps per CPU-second is the per-core figure, wall-clock time is not.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: u64 = s.split_whitespace().next()?.parse().ok()?;
    Some(ns as f64 * 1e-9)
}

/// A `u64` written in decimal or as `0x` hex (underscores allowed), for clap.
fn parse_u64_hex(text: &str) -> std::result::Result<u64, String> {
    let t = text.trim().replace('_', "");
    let parsed = match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(hex) => u64::from_str_radix(hex, 16),
        None => t.parse(),
    };
    parsed.map_err(|e| format!("`{text}` is not a decimal or 0x-hex u64: {e}"))
}

fn bench_env(beams: &str, scenario: &str, steps: u64, runs: usize, json: bool) -> Result<ExitCode> {
    use relax::rl::env::{Env, EnvConfig, WorldPool, drive};
    if steps == 0 || runs == 0 {
        bail!("--steps and --runs must be >= 1");
    }
    let mut rows = Vec::new();
    println!(
        "| beams | steps/run | runs | best steps/CPU-s | median steps/CPU-s | median steps/s (wall) | us/step (best) | vs {:.0}k target | fingerprint (first run) |",
        ENV_TARGET_STEPS_PER_S / 1e3
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for b in beams.split(',').map(str::trim).filter(|b| !b.is_empty()) {
        let beams: usize = b.parse().with_context(|| format!("--beams: `{b}`"))?;
        let cfg = EnvConfig {
            scenario: scenario.into(),
            beams,
            ..EnvConfig::default()
        };
        let pool = WorldPool::new(&cfg)?;
        let mut env = Env::new(&cfg, pool)?;
        // Warm-up: caches, allocations, CPU frequency.
        drive(&mut env, steps.min(5_000), 1_000_000)?;
        let (mut rates, mut walls) = (Vec::with_capacity(runs), Vec::with_capacity(runs));
        // Each run starts from its own seeds; the first's fingerprint depends only on the
        // build's arithmetic and the settings, not on the warm-up (every reset reseeds).
        let mut fingerprint = None;
        for run in 0..runs {
            let (t0, c0) = (std::time::Instant::now(), thread_cpu_s());
            let drove = drive(&mut env, steps, run as u64 * 100_000)?;
            fingerprint.get_or_insert(drove.fingerprint);
            let wall = t0.elapsed().as_secs_f64();
            let cpu = match (c0, thread_cpu_s()) {
                (Some(a), Some(b)) if b > a => b - a,
                _ => wall,
            };
            rates.push(steps as f64 / cpu);
            walls.push(steps as f64 / wall);
        }
        rates.sort_by(f64::total_cmp);
        walls.sort_by(f64::total_cmp);
        let best = rates[rates.len() - 1];
        let median = rates[rates.len() / 2];
        let wall_median = walls[walls.len() / 2];
        let verdict = if best >= ENV_TARGET_STEPS_PER_S {
            "met".to_string()
        } else {
            format!(
                "missed by {:.0}% ({:.2}x short)",
                100.0 * (1.0 - best / ENV_TARGET_STEPS_PER_S),
                ENV_TARGET_STEPS_PER_S / best
            )
        };
        let fingerprint = format!("{:016x}", fingerprint.unwrap_or_default());
        println!(
            "| {beams} | {steps} | {runs} | {best:.0} | {median:.0} | {wall_median:.0} | {:.2} | {verdict} | {fingerprint} |",
            1e6 / best
        );
        rows.push(serde_json::json!({
            "beams": beams, "steps": steps, "runs": runs, "best_steps_per_cpu_s": best,
            "median_steps_per_cpu_s": median, "median_steps_per_wall_s": wall_median,
            "target_steps_per_s": ENV_TARGET_STEPS_PER_S,
            "met": best >= ENV_TARGET_STEPS_PER_S, "fingerprint": fingerprint,
        }));
    }
    if json {
        println!("{}", serde_json::Value::Array(rows));
    }
    Ok(ExitCode::SUCCESS)
}

fn bench(what: BenchCmd) -> Result<ExitCode> {
    match what {
        BenchCmd::Plan {
            seeds,
            maps,
            shared,
            ompl_json,
            ompl,
            ompl_runs,
            json,
        } => {
            use relax::planning::bench::{
                BenchOptions, MapKind, load_bench_map, ompl_options_for, run_bench, run_ompl,
            };
            let mut kinds = Vec::new();
            for m in maps.split(',').map(str::trim).filter(|m| !m.is_empty()) {
                kinds.push(match m {
                    "rects24" => MapKind::Rects24,
                    "rects41" => MapKind::Rects41,
                    "maze" => MapKind::Maze,
                    other => bail!("--maps: unknown map {other:?} (known: rects24, rects41, maze)"),
                });
            }
            let mut extra = Vec::new();
            if shared.is_dir() {
                for name in ["rects24_s1", "rects41_s2", "maze_s3"] {
                    let yaml = shared.join(format!("{name}.yaml"));
                    if yaml.exists() {
                        extra.push(load_bench_map(&yaml)?);
                    }
                }
            } else {
                eprintln!("note: {} not found; shared maps skipped", shared.display());
            }
            // The farm's survey map (fences, house, trees; 0.1 m cells), house to tower.
            let farm = Scenario::builtin("farm")?;
            extra.push(relax::planning::bench::BenchMap {
                name: "farm".into(),
                grid: relax::planning::OccGrid::try_from_map(&relax::sim::survey::survey_map(
                    &farm, 0.1,
                ))?,
                start: [farm.start.x, farm.start.y],
                goal: [farm.target.x, farm.target.y],
            });
            let opts = BenchOptions {
                maps: kinds,
                extra_maps: extra,
                seeds,
                ..BenchOptions::default()
            };
            let mut report = run_bench(&opts)?;
            if let Some(p) = ompl_json {
                let text = std::fs::read_to_string(&p)
                    .with_context(|| format!("cannot read {}", p.display()))?;
                report = report
                    .with_ompl(&text)
                    .with_context(|| format!("{}: not OMPL bench JSON", p.display()))?;
            }
            if ompl {
                let mut o = ompl_options_for(&report, &opts, &shared);
                if o.only.is_empty() {
                    bail!("--ompl: no shared map YAML in {}", shared.display());
                }
                o.maps_dir = std::fs::canonicalize(&shared)
                    .with_context(|| format!("cannot resolve {}", shared.display()))?;
                o.runs = ompl_runs.unwrap_or(seeds);
                report = report.with_ompl_entries(&run_ompl(&o)?);
            }
            println!("{}", report.table());
            if json {
                println!("{}", serde_json::to_string(&report)?);
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCmd::Slam {
            data,
            max_scans,
            slam,
            survey_seeds,
            loc_seeds,
            lidar_salt,
            json,
        } => {
            use relax::mapping::bench::{BenchOptions, bench_dataset};
            let salt_note = if lidar_salt == relax::sim::sitl::LIDAR_SALT {
                String::new()
            } else {
                format!(", lidar salt {lidar_salt:#x}")
            };
            // Hess et al., ICRA 2016, Table II (mean, std of translation m and rotation deg).
            let published = [
                (
                    "aces",
                    (0.0375, 0.0426, 0.373, 0.469),
                    (0.044, 0.044, 0.4, 0.4),
                    1366.0,
                    41.0,
                ),
                (
                    "fr079",
                    (0.0452, 0.0354, 0.538, 0.718),
                    (0.056, 0.042, 0.6, 0.6),
                    1061.0,
                    62.0,
                ),
            ];
            let mut opts = BenchOptions {
                max_scans,
                ..Default::default()
            };
            if let Some(j) = slam {
                opts.slam = serde_json::from_str(&j).context("--slam is SlamOptions JSON")?;
                let problems = opts.slam.problems("--slam");
                if !problems.is_empty() {
                    bail!("--slam: {}", problems.join("; "));
                }
            }
            let mut out = serde_json::Map::new();
            let mut aces_rt = None;
            println!(
                "| dataset | system | trans mean +- std (m) | rot mean +- std (deg) | local trans (m, <=10 s apart) | scans/s | real-time factor | peak memory (MiB) |"
            );
            println!("|---|---|---|---|---|---|---|---|");
            let system = if opts.slam.loop_closure.enabled {
                "relax (loop closure)"
            } else {
                "relax (no loop closure)"
            };
            for (name, carto, graph, data_s, carto_s) in published {
                let clf = ["clf", "clf.bz2"]
                    .iter()
                    .map(|e| data.join(format!("{name}.{e}")))
                    .find(|p| p.exists())
                    .with_context(|| format!("{name}.clf(.bz2) not found in {}", data.display()))?;
                let (log, _guard) = plain_log(&clf)?;
                peak_rss_reset();
                let r = bench_dataset(&log, &data.join(format!("{name}.relations")), &opts)?;
                let peak_mib = peak_rss_mib();
                let local = r
                    .local
                    .as_ref()
                    .map(|l| format!("{:.4} +- {:.4}", l.trans_mean_m, l.trans_std_m))
                    .unwrap_or_else(|| "-".into());
                println!(
                    "| {name} | {system} | {:.4} +- {:.4} | {:.3} +- {:.3} | {local} | {:.0} | {:.0}x | {} |",
                    r.trans_mean_m,
                    r.trans_std_m,
                    r.rot_mean_deg,
                    r.rot_std_deg,
                    r.scans_per_s,
                    r.realtime_factor,
                    peak_mib.map_or_else(|| "-".to_string(), |m| format!("{m:.1}"))
                );
                println!(
                    "| {name} | Cartographer (published) | {:.4} +- {:.4} | {:.3} +- {:.3} | | | {:.0}x | |",
                    carto.0,
                    carto.1,
                    carto.2,
                    carto.3,
                    data_s / carto_s
                );
                println!(
                    "| {name} | Graph Mapping (published) | {:.3} +- {:.3} | {:.1} +- {:.1} | | | | |",
                    graph.0, graph.1, graph.2, graph.3
                );
                out.insert(
                    name.to_string(),
                    serde_json::json!({
                        "trans_mean_m": r.trans_mean_m,
                        "trans_std_m": r.trans_std_m,
                        "rot_mean_deg": r.rot_mean_deg,
                        "rot_std_deg": r.rot_std_deg,
                        "scans_per_s": r.scans_per_s,
                        "realtime_factor": r.realtime_factor,
                        "peak_rss_mib": peak_mib,
                    }),
                );
                if name == "aces" {
                    aces_rt = Some(r.realtime_factor);
                }
            }
            // The SITL survey: relax maps the arena in lockstep; ground truth scores it.
            println!();
            println!(
                "| SITL survey (arena, lockstep, PX4 heading wander 0.01 rad{salt_note}) | scans | ATE RMS, aligned (m) | map frame turned (deg) | ATE RMS, PX4 frame (m) | online ATE RMS, PX4 frame (m) | map precision | map recall |"
            );
            println!("|---|---|---|---|---|---|---|---|");
            let mut surveys = Vec::new();
            let (sc, cfg, mut lopts) = relax::sim::survey::arena_survey();
            lopts.lidar_salt = lidar_salt;
            for seed in 1..=survey_seeds {
                let policy = Flight::policy_from_config(&cfg).context("survey policy")?;
                let run = run_mission(sc.clone(), seed, cfg.clone(), policy, None, &lopts);
                let survey =
                    relax::sim::survey::score_survey(&sc, seed, &run).with_context(|| {
                        format!(
                            "the SITL survey (seed {seed}) produced no map or track: {}",
                            run.report.summary()
                        )
                    })?;
                println!(
                    "| seed {seed} | {} | {:.3} | {:.2} | {:.3} | {:.3} | {:.3} | {:.3} |",
                    survey.scans,
                    survey.ate_aligned_m,
                    survey.frame_yaw_deg,
                    survey.ate_m,
                    survey.online_ate_m,
                    survey.map.precision,
                    survey.map.recall
                );
                surveys.push(survey);
            }
            let mean = |f: &dyn Fn(&relax::sim::survey::SurveyScore) -> f64| {
                surveys.iter().map(f).sum::<f64>() / surveys.len() as f64
            };
            let (aligned, px4) = (mean(&|s| s.ate_aligned_m), mean(&|s| s.ate_m));
            let (precision, recall) = (mean(&|s| s.map.precision), mean(&|s| s.map.recall));
            println!(
                "| **mean of {} seeds** | | **{aligned:.3}** | | **{px4:.3}** | {:.3} | {precision:.3} | {recall:.3} |",
                surveys.len(),
                mean(&|s| s.online_ate_m)
            );
            out.insert("sitl_survey".into(), serde_json::to_value(surveys[0])?);
            out.insert(
                "sitl_survey_seeds".into(),
                serde_json::json!({
                    "seeds": surveys,
                    "ate_aligned_mean_m": aligned,
                    "ate_mean_m": px4,
                    "precision_mean": precision,
                    "recall_mean": recall,
                    "lidar_salt": lidar_salt,
                }),
            );
            // The GPS-denied circuit (localization mode): PX4 flies on relax's
            // ODOMETRY alone; a flight is flown when it reaches the target without a failsafe.
            println!();
            let (lsc, lcfg, mut lopts) =
                relax::sim::survey::arena_localization(relax::sim::survey::gps_denied());
            lopts.lidar_salt = lidar_salt;
            let mut flights = Vec::new();
            for seed in 1..=loc_seeds {
                let policy = Flight::policy_from_config(&lcfg).context("localization policy")?;
                let run = run_mission(lsc.clone(), seed, lcfg.clone(), policy, None, &lopts);
                let score = relax::sim::survey::score_estimate(&run);
                if !score.flown {
                    // Which flights failed, and how: the outcome and relax's last words.
                    let last = run.notes.iter().rev().take(2).rev();
                    let last: Vec<&str> = last.map(|(_, n)| n.as_str()).collect();
                    eprintln!(
                        "GPS-denied circuit, seed {seed} not flown: {}; last notes {last:?}",
                        run.report.summary()
                    );
                }
                flights.push(score);
            }
            let flown = flights.iter().filter(|f| f.flown).count();
            let sorted = |f: &dyn Fn(&relax::sim::survey::EstimateScore) -> f64| {
                let mut v: Vec<f64> = flights.iter().map(f).collect();
                v.sort_by(f64::total_cmp);
                v
            };
            let (rms, max) = (sorted(&|f| f.rms_m), sorted(&|f| f.max_m));
            let median = |v: &[f64]| v[v.len() / 2];
            println!(
                "| SITL GPS-denied circuit (arena, lockstep{salt_note}) | seeds | flown (reached, no failsafe) | PX4 error RMS, median (m) | PX4 error max, median (m) | worst max (m) |"
            );
            println!("|---|---|---|---|---|---|");
            println!(
                "| seeds 1-{loc_seeds} | {loc_seeds} | {flown} ({:.1}%) | {:.3} | {:.3} | {:.3} |",
                100.0 * flown as f64 / flights.len() as f64,
                median(&rms),
                median(&max),
                max[max.len() - 1]
            );
            out.insert(
                "sitl_gps_denied".into(),
                serde_json::json!({
                    "seeds": loc_seeds,
                    "flown": flown,
                    "rms_median_m": median(&rms),
                    "max_median_m": median(&max),
                    "max_worst_m": max[max.len() - 1],
                    "flights": flights,
                    "lidar_salt": lidar_salt,
                }),
            );
            println!();
            if let Some(rt) = aces_rt {
                println!(
                    "{}",
                    target_line("ACES real-time factor on one core", rt, 100.0, true, "x")
                );
            }
            println!(
                "{}",
                target_line(
                    &format!(
                        "SITL survey ATE RMS (aligned, the TUM definition), mean of {survey_seeds} seeds"
                    ),
                    aligned,
                    0.05,
                    false,
                    " m"
                )
            );
            println!(
                "{}",
                target_line(
                    &format!(
                        "SITL survey ATE RMS in PX4's frame (no alignment), mean of {survey_seeds} seeds"
                    ),
                    px4,
                    0.05,
                    false,
                    " m"
                )
            );
            if json {
                println!("{}", serde_json::Value::Object(out));
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCmd::Env {
            beams,
            scenario,
            steps,
            runs,
            json,
        } => bench_env(&beams, &scenario, steps, runs, json),
        BenchCmd::Decision {
            scenario,
            episodes,
            json,
        } => {
            let sc = load_scenario(&scenario)?;
            let cfg = Config::default();
            // Re-plans handed back after the decision, as relaxd runs them (on its blocking
            // pool, off the decision loop): a lockstep flight otherwise runs them inside it.
            let opts = LockstepOptions {
                time_decisions: true,
                replan_latency: Some(std::time::Duration::ZERO),
                ..Default::default()
            };
            let mut all = Vec::new();
            for seed in 0..episodes {
                let policy = Flight::policy_from_config(&cfg)?;
                let planner = Some(survey_planner(&sc, &cfg)?);
                let run = run_mission(sc.clone(), seed, cfg.clone(), policy, planner, &opts);
                all.extend(run.decision_ns);
            }
            all.sort_unstable();
            let p50 = percentile(&all, 0.5) / 1e3;
            let p99 = percentile(&all, 0.99) / 1e3;
            let max = all.last().copied().unwrap_or(0) as f64 / 1e3;
            println!("| what | decisions | p50 (us) | p99 (us) | max (us) |");
            println!("|---|---|---|---|---|");
            println!(
                "| scan -> setpoint (baseline, {}) | {} | {:.2} | {:.2} | {:.2} |",
                sc.name,
                all.len(),
                p50,
                p99,
                max
            );
            if json {
                println!(
                    "{}",
                    serde_json::json!({"decisions": all.len(), "p50_us": p50, "p99_us": p99, "max_us": max})
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // The in-process cores (lockstep sims, eval, train) log through tracing too; quiet unless
    // asked for (`RUST_LOG=relax::mission=trace` shows every navigator decision).
    if let Ok(filter) = tracing_subscriber::EnvFilter::try_from_default_env() {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .init();
    }
    let r = match cli.cmd {
        Cmd::Sim(a) => sim(a),
        Cmd::Eval(a) => eval::eval(a),
        Cmd::Plan(a) => plan(a),
        Cmd::Map(a) => map(a),
        Cmd::Train(a) => train::train(a),
        Cmd::Bench { what } => bench(what),
    };
    match r {
        Ok(code) => code,
        Err(e) => {
            eprintln!("relax: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// Resets the process's peak resident set size (Linux: `5` to `/proc/self/clear_refs`), so
/// [`peak_rss_mib`] measures from here. Elsewhere, or without the file, the peak stays the
/// process's whole-life peak.
fn peak_rss_reset() {
    if let Err(e) = std::fs::write("/proc/self/clear_refs", "5") {
        tracing::debug!("cannot reset the peak RSS (/proc/self/clear_refs): {e}");
    }
}

/// The process's peak resident set size (`VmHWM` in `/proc/self/status`), MiB; `None` where
/// the file is not there.
fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

/// One target line of a benchmark: the measured value, the target, and met or missed by how
/// many times (`higher_is_better`: at least the target; otherwise at most).
fn target_line(what: &str, value: f64, target: f64, higher_is_better: bool, unit: &str) -> String {
    let (met, ratio) = if higher_is_better {
        (value >= target, target / value)
    } else {
        (value <= target, value / target)
    };
    let bound = if higher_is_better {
        "at least"
    } else {
        "at most"
    };
    let verdict = if met {
        "met".to_string()
    } else {
        format!("missed by {ratio:.1}x")
    };
    format!("target: {what} {bound} {target}{unit}: {value:.3}{unit}, {verdict}")
}
