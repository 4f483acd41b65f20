//! `relax`: the bench tool: simulate, evaluate, benchmark (and later map, plan, train).
//! Argument parsing and printing only; the work is in the library.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use relax::config::Config;
use relax::flight::Flight;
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
    /// Lockstep episodes (simulated time, no sockets) with the baseline policy, as a table.
    Eval(EvalArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
}

#[derive(clap::Args, Debug)]
struct SimArgs {
    /// Scenario: a built-in name (empty, arena, farm) or a path to a scenario TOML.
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
    /// With --serve: also create this symlink to the lidar's pseudo-terminal.
    #[arg(long)]
    lidar_link: Option<PathBuf>,
}

#[derive(clap::Args, Debug)]
struct EvalArgs {
    /// Scenario name or path.
    #[arg(long, default_value = "farm")]
    scenario: String,
    /// Number of episodes (seeds seed..seed+episodes).
    #[arg(long, default_value_t = 20)]
    episodes: u64,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Config file for the daemon core.
    #[arg(long)]
    config: Option<PathBuf>,
    /// JSON output (one object on the last line).
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand, Debug)]
enum BenchCmd {
    /// Per-scan decision time of the daemon core (navigator + policy) over lockstep missions:
    /// p50/p99 table.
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

fn load_scenario(name: &str) -> Result<Scenario> {
    let p = Path::new(name);
    if name.ends_with(".toml") || p.exists() {
        Ok(Scenario::load(p)?)
    } else {
        Ok(Scenario::builtin(name)?)
    }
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
            "png": png.display().to_string(),
        });
        println!("{v}");
    }
}

fn sim(args: SimArgs) -> Result<ExitCode> {
    let scenario = load_scenario(&args.scenario)?;
    if args.lockstep {
        let cfg = load_config(&args.config)?;
        let policy = Flight::policy_from_config(&cfg);
        let run = run_mission(
            scenario.clone(),
            args.seed,
            cfg,
            policy,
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
    let log = std::fs::File::create(&log_path)
        .with_context(|| format!("cannot create {}", log_path.display()))?;
    let t = sitl.target_local();
    let mut cmd = Command::new(relaxd_path()?);
    cmd.arg("--serial")
        .arg(server.lidar_path())
        .arg("--mavlink")
        .arg(format!("udpin:127.0.0.1:{}", opts.companion_port()))
        .arg("--target")
        .arg(format!("{:.3},{:.3}", t[0], t[1]))
        .arg("--altitude")
        .arg(format!("{}", scenario.altitude))
        .arg("--time-limit")
        .arg(format!("{}", scenario.time_limit_s))
        .arg("--log")
        .arg("text")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    if let Some(c) = &args.config {
        cmd.arg("--config").arg(c);
    }
    if std::env::var_os("RUST_LOG").is_none() {
        cmd.env("RUST_LOG", "info,relax=debug");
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
        |ev| match ev {
            ServeEvent::Progress(s) => {
                let p = s.position_world();
                println!(
                    "[{:6.1}s] pos ({:6.1}, {:6.1}, {:4.1}) to target {:5.1} m{}",
                    s.now().as_secs_f64(),
                    p.x,
                    p.y,
                    p.z,
                    s.distance_to_target(),
                    if s.px4().armed() { ", armed" } else { "" }
                );
            }
            ServeEvent::CompanionText(t) => println!("  relaxd: {t}"),
        },
        |s| {
            let t = s.now().as_secs_f64();
            if daemon_exit.is_none()
                && let Ok(Some(st)) = child.try_wait()
            {
                daemon_exit = Some(st);
                end_at.get_or_insert(t + 1.0);
            }
            if end_at.is_none() && (s.flight_over() || !s.collisions().is_empty()) {
                end_at = Some(t + 3.0);
            }
            end_at.is_some_and(|e| t >= e) || t >= limit
        },
    );
    if daemon_exit.is_none() {
        let _ = nix::sys::signal::kill(
            nix::unistd::Pid::from_raw(child.id() as i32),
            nix::sys::signal::Signal::SIGTERM,
        );
        for _ in 0..50 {
            if let Ok(Some(st)) = child.try_wait() {
                daemon_exit = Some(st);
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        if daemon_exit.is_none() {
            let _ = child.kill();
            daemon_exit = child.wait().ok();
        }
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
    }
}

fn percentile(sorted: &[u64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i] as f64
}

fn eval(args: EvalArgs) -> Result<ExitCode> {
    let scenario = load_scenario(&args.scenario)?;
    let cfg = load_config(&args.config)?;
    let mut rows = Vec::new();
    for seed in args.seed..args.seed + args.episodes {
        let policy = Flight::policy_from_config(&cfg);
        let run = run_mission(
            scenario.clone(),
            seed,
            cfg.clone(),
            policy,
            &LockstepOptions::default(),
        );
        println!("  {}", run.report.summary());
        rows.push(run.report);
    }
    let n = rows.len().max(1) as f64;
    let count = |o: SimOutcome| rows.iter().filter(|r| r.outcome == o).count() as f64 / n;
    let reached: Vec<&MissionReport> = rows
        .iter()
        .filter(|r| r.outcome == SimOutcome::Reached)
        .collect();
    let path_ratio = if reached.is_empty() {
        f64::NAN
    } else {
        reached
            .iter()
            .map(|r| r.path_m / r.direct_m.max(1e-9))
            .sum::<f64>()
            / reached.len() as f64
    };
    let mean_time = if reached.is_empty() {
        f64::NAN
    } else {
        reached.iter().map(|r| r.time_s).sum::<f64>() / reached.len() as f64
    };
    println!();
    println!(
        "| policy | episodes | success | collision | timeout | mean time (s) | path / direct |"
    );
    println!("|---|---|---|---|---|---|---|");
    println!(
        "| baseline | {} | {:.0}% | {:.0}% | {:.0}% | {:.1} | {:.2} |",
        rows.len(),
        100.0 * count(SimOutcome::Reached),
        100.0 * count(SimOutcome::Collided),
        100.0 * count(SimOutcome::Timeout),
        mean_time,
        path_ratio
    );
    if args.json {
        let v = serde_json::json!([{
            "name": "baseline",
            "episodes": rows.len(),
            "success_rate": count(SimOutcome::Reached),
            "collision_rate": count(SimOutcome::Collided),
            "timeout_rate": count(SimOutcome::Timeout),
            "path_ratio": path_ratio,
        }]);
        println!("{v}");
    }
    Ok(ExitCode::SUCCESS)
}

fn bench(what: BenchCmd) -> Result<ExitCode> {
    match what {
        BenchCmd::Decision {
            scenario,
            episodes,
            json,
        } => {
            let sc = load_scenario(&scenario)?;
            let cfg = Config::default();
            let opts = LockstepOptions {
                time_decisions: true,
                ..Default::default()
            };
            let mut all = Vec::new();
            for seed in 0..episodes {
                let policy = Flight::policy_from_config(&cfg);
                let run = run_mission(sc.clone(), seed, cfg.clone(), policy, &opts);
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
    let r = match cli.cmd {
        Cmd::Sim(a) => sim(a),
        Cmd::Eval(a) => eval(a),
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
