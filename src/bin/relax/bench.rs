//! `relax bench`: the planners, the mapper, the RL environment and the decision loop, as
//! tables (and JSON).

use super::cli::{emit_json, parse_u64_hex, scenario_arg};
use super::map::plain_log;
use super::{load_scenario, survey_planner};
use anyhow::{Context, Result, bail};
use clap::Subcommand;
use relax::config::Config;
use relax::flight::Flight;
use relax::sim::lockstep::{LockstepOptions, run_mission};
use relax::sim::render::{CHART_COLOURS, Chart, ChartAxis, Guide, Series};
use relax::sim::scenario::Scenario;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// `relax bench plan --maps`: the generated benchmark maps.
#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchMapArg {
    /// Random rectangles, about 24% of the cells.
    Rects24,
    /// Random rectangles, about 41% of the cells.
    Rects41,
    /// A maze.
    Maze,
}

#[derive(Subcommand, Debug)]
pub enum BenchCmd {
    /// The mission planners on generated maps (1000 x 1000 cells: rectangles at ~24% and ~41%,
    /// a maze), the benchmark maps (data/maps) and the farm's survey map, beside OMPL's published
    /// native timings.
    Plan {
        /// Runs per sampling planner (median reported), >= 1.
        #[arg(long, default_value_t = 20, allow_negative_numbers = true,
              value_parser = clap::value_parser!(u64).range(1..))]
        seeds: u64,
        /// Generated maps, comma-separated.
        #[arg(
            long,
            value_enum,
            value_delimiter = ',',
            default_value = "rects24,rects41,maze"
        )]
        maps: Vec<BenchMapArg>,
        /// Also the benchmark maps in this folder (data/maps of the repository; skipped if
        /// absent).
        #[arg(long, alias = "shared", default_value = "data/maps")]
        maps_dir: PathBuf,
        /// OMPL wheel results (JSON from bench/ompl/run.py) to print beside ours.
        #[arg(long, conflicts_with = "ompl")]
        ompl_json: Option<PathBuf>,
        /// Run the OMPL side too (bench/ompl/run.py on the benchmark maps; runs
        /// bench/ompl/setup.sh first if .venv-bench is missing) and print it beside ours.
        #[arg(long)]
        ompl: bool,
        /// Runs per OMPL planner and map (default: --seeds). Only with --ompl.
        #[arg(long, requires = "ompl", conflicts_with = "ompl_json", allow_negative_numbers = true,
              value_parser = clap::value_parser!(u64).range(1..))]
        ompl_runs: Option<u64>,
    },
    /// The mapper on the ACES and Freiburg 079 logs: the Kuemmerle relations metric beside
    /// Cartographer's and Graph Mapping's published figures.
    Slam {
        /// Folder with aces.clf(.bz2), aces.relations, fr079.clf(.bz2), fr079.relations
        /// (data/slam of the repository).
        #[arg(long, default_value = "data/slam")]
        data: PathBuf,
        /// Replay only this many scans per log.
        #[arg(long, allow_negative_numbers = true)]
        max_scans: Option<usize>,
        /// Mapper settings as `SlamOptions` JSON, unset fields at their defaults (tuning
        /// experiments), e.g. '{"loop_closure":{"min_constraint_ratio":0.1}}'.
        #[arg(long, value_parser = slam_options_arg)]
        slam: Option<Box<relax::mapping::SlamOptions>>,
        /// Fly the lockstep SITL survey with seeds 1..=N and print each and their mean (one
        /// seed is a noisy yardstick: seeds differ by more than most settings do), >= 1.
        #[arg(long, default_value_t = 6, allow_negative_numbers = true,
              value_parser = clap::value_parser!(u64).range(1..))]
        survey_seeds: u64,
        /// Fly the lockstep GPS-denied localization circuit (the arena, PX4 on relax's
        /// ODOMETRY alone) with seeds 1..=N and print how many flew it and PX4's error, >= 1.
        #[arg(long, default_value_t = 20, allow_negative_numbers = true,
              value_parser = clap::value_parser!(u64).range(1..))]
        loc_seeds: u64,
        /// The SITL lidar's noise salt for both (decimal or 0x hex); the default is the noise
        /// the mapper and localizer were tuned on, another gives fresh noise.
        #[arg(long, value_parser = parse_u64_hex, default_value_t = relax::sim::sitl::LIDAR_SALT,
              allow_negative_numbers = true)]
        lidar_salt: u64,
        /// Also draw PX4's position error in each GPS-denied flight against the distance
        /// flown, and the median over the flights, to this PNG.
        #[arg(long, value_name = "FILE")]
        png: Option<PathBuf>,
    },
    /// Steps per second of the lockstep RL environment (`relax::rl::env`), one core, against
    /// the 100k steps/s target: a table per beam count, per CPU-second of the
    /// benchmark thread (and wall-clock, for comparison on a busy machine).
    Env {
        /// Beams per revolution, comma-separated (8 shows the cost of everything but the lidar).
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "360,36,8",
            allow_negative_numbers = true
        )]
        beams: Vec<usize>,
        /// Scenario name or path (the training default).
        #[arg(long, default_value = "train", value_parser = scenario_arg)]
        scenario: String,
        /// Steps per timed run, >= 1.
        #[arg(long, default_value_t = 50_000, allow_negative_numbers = true,
              value_parser = clap::value_parser!(u64).range(1..))]
        steps: u64,
        /// Timed runs per beam count (best and median reported: the machine may be shared), >= 1.
        #[arg(long, default_value_t = 5, allow_negative_numbers = true,
              value_parser = clap::value_parser!(u64).range(1..))]
        runs: u64,
        /// Also draw steps per second against beams (best and median per CPU-second, median
        /// per wall-clock second, the target) to this PNG.
        #[arg(long, value_name = "FILE")]
        png: Option<PathBuf>,
    },
    /// Per-scan decision time of the daemon core (navigator + policy) over lockstep missions,
    /// with the in-flight re-plans off the decision as relaxd runs them: p50/p99 table.
    Decision {
        /// Scenario name or path.
        #[arg(long, default_value = "farm", value_parser = scenario_arg)]
        scenario: String,
        /// Missions to fly, >= 1.
        #[arg(long, default_value_t = 5, allow_negative_numbers = true,
              value_parser = clap::value_parser!(u64).range(1..))]
        episodes: u64,
        /// Record each mission into this folder as relaxd does (its writer thread beside the
        /// decisions, a queue that drops rather than waits), to time the decisions with it.
        #[arg(long, value_name = "DIR")]
        record: Option<PathBuf>,
        /// Also draw the share of re-plans and of decisions done within each latency budget
        /// (with the re-plan target and deadline) to this PNG.
        #[arg(long, value_name = "FILE")]
        png: Option<PathBuf>,
    },
}

/// `relax bench slam --slam`: `SlamOptions` JSON, judged before any log is read.
fn slam_options_arg(text: &str) -> std::result::Result<Box<relax::mapping::SlamOptions>, String> {
    let opts: relax::mapping::SlamOptions =
        serde_json::from_str(text).map_err(|e| format!("not SlamOptions JSON: {e}"))?;
    let problems = opts.problems("--slam");
    if problems.is_empty() {
        Ok(Box::new(opts))
    } else {
        Err(problems.join("; "))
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

fn bench_env(
    beams: &[usize],
    scenario: &str,
    steps: u64,
    runs: u64,
    png: Option<&Path>,
    json: bool,
) -> Result<ExitCode> {
    use relax::rl::env::{Env, EnvConfig, WorldPool, drive};
    let runs = runs as usize;
    let mut rows = Vec::new();
    // (beams, best, median) per CPU-second and the wall-clock median, for the plot.
    let mut curves = Vec::new();
    println!(
        "| beams | steps/run | runs | best steps/CPU-s | median steps/CPU-s | median steps/s (wall) | us/step (best) | vs {:.0}k target | fingerprint (first run) |",
        ENV_TARGET_STEPS_PER_S / 1e3
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for &beams in beams {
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
        curves.push([beams as f64, best, median, wall_median]);
        rows.push(serde_json::json!({
            "beams": beams, "steps": steps, "runs": runs, "best_steps_per_cpu_s": best,
            "median_steps_per_cpu_s": median, "median_steps_per_wall_s": wall_median,
            "target_steps_per_s": ENV_TARGET_STEPS_PER_S,
            "met": best >= ENV_TARGET_STEPS_PER_S, "fingerprint": fingerprint,
        }));
    }
    if let Some(path) = png {
        write_chart(path, &env_chart(scenario, steps, runs, &curves))?;
    }
    if json {
        emit_json(&rows)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// `bench env --png`: steps per second against beams on a log axis, one curve per statistic.
fn env_chart(scenario: &str, steps: u64, runs: usize, curves: &[[f64; 4]]) -> Chart {
    let mut chart = Chart::new(
        format!("RL environment ({scenario}): {steps} steps x {runs} runs per beam count"),
        "beams per revolution",
        "steps per second",
    );
    chart.x = ChartAxis::log("beams per revolution");
    for (k, label) in [
        "best, per CPU-second",
        "median, per CPU-second",
        "median, per wall-clock second",
    ]
    .into_iter()
    .enumerate()
    {
        let points = curves.iter().map(|c| [c[0], c[k + 1]]).collect();
        chart
            .series
            .push(Series::new(label, points, CHART_COLOURS[k]));
    }
    chart.guides.push(Guide {
        vertical: false,
        at: ENV_TARGET_STEPS_PER_S,
        label: format!("target {:.0}k per core", ENV_TARGET_STEPS_PER_S / 1e3),
        colour: CHART_COLOURS[6],
    });
    chart
}

/// Writes a `--png` chart and says where.
fn write_chart(path: &Path, chart: &Chart) -> Result<()> {
    relax::sim::render::chart_png(path, chart)?;
    println!("wrote {}", path.display());
    Ok(())
}

/// The share of `sorted` durations (nanoseconds) done within each budget, as a step curve of
/// at most about 400 steps: `[budget ms, percent]`.
fn within_budget(sorted: &[u64]) -> Vec<[f64; 2]> {
    let n = sorted.len();
    let stride = n.div_ceil(400).max(1);
    let mut points = Vec::new();
    let mut below = 0.0;
    for i in (stride - 1..n)
        .step_by(stride)
        .chain((n > 0).then_some(n - 1))
    {
        let ms = sorted[i] as f64 / 1e6;
        let share = 100.0 * (i + 1) as f64 / n as f64;
        points.push([ms, below]);
        points.push([ms, share]);
        below = share;
    }
    points.dedup();
    points
}

pub fn bench(what: BenchCmd, json: bool) -> Result<ExitCode> {
    match what {
        BenchCmd::Plan {
            seeds,
            maps,
            maps_dir,
            ompl_json,
            ompl,
            ompl_runs,
        } => {
            use relax::planning::bench::{
                BenchOptions, MapKind, load_bench_map, ompl_options_for, run_bench, run_ompl,
            };
            let kinds = maps
                .iter()
                .map(|m| match m {
                    BenchMapArg::Rects24 => MapKind::Rects24,
                    BenchMapArg::Rects41 => MapKind::Rects41,
                    BenchMapArg::Maze => MapKind::Maze,
                })
                .collect();
            let mut extra = Vec::new();
            if maps_dir.is_dir() {
                for name in ["rects24_s1", "rects41_s2", "maze_s3"] {
                    let yaml = maps_dir.join(format!("{name}.yaml"));
                    if yaml.exists() {
                        extra.push(load_bench_map(&yaml)?);
                    }
                }
            } else {
                eprintln!(
                    "note: {} not found; benchmark maps skipped",
                    maps_dir.display()
                );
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
                let mut o = ompl_options_for(&report, &opts, &maps_dir);
                if o.only.is_empty() {
                    bail!("--ompl: no benchmark map YAML in {}", maps_dir.display());
                }
                o.maps_dir = std::fs::canonicalize(&maps_dir)
                    .with_context(|| format!("cannot resolve {}", maps_dir.display()))?;
                o.runs = ompl_runs.unwrap_or(seeds);
                report = report.with_ompl_entries(&run_ompl(&o)?);
            }
            println!("{}", report.table());
            if json {
                emit_json(&report)?;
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
            png,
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
            if let Some(slam) = slam {
                opts.slam = *slam;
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
                        "system": system,
                        "trans_mean_m": r.trans_mean_m,
                        "trans_std_m": r.trans_std_m,
                        "rot_mean_deg": r.rot_mean_deg,
                        "rot_std_deg": r.rot_std_deg,
                        "local_trans_mean_m": r.local.as_ref().map(|l| l.trans_mean_m),
                        "local_trans_std_m": r.local.as_ref().map(|l| l.trans_std_m),
                        "scans_per_s": r.scans_per_s,
                        "realtime_factor": r.realtime_factor,
                        "peak_rss_mib": peak_mib,
                        "published": {
                            "cartographer": {
                                "trans_mean_m": carto.0, "trans_std_m": carto.1,
                                "rot_mean_deg": carto.2, "rot_std_deg": carto.3,
                                "realtime_factor": data_s / carto_s,
                            },
                            "graph_mapping": {
                                "trans_mean_m": graph.0, "trans_std_m": graph.1,
                                "rot_mean_deg": graph.2, "rot_std_deg": graph.3,
                            },
                        },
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
            let mut tracks = Vec::new();
            for seed in 1..=loc_seeds {
                let policy = Flight::policy_from_config(&lcfg).context("localization policy")?;
                let run = run_mission(lsc.clone(), seed, lcfg.clone(), policy, None, &lopts);
                let score = relax::sim::survey::score_estimate(&run);
                if png.is_some() {
                    tracks.push((score.flown, error_by_distance(&run)));
                }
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
            if let Some(path) = png {
                write_chart(&path, &gps_denied_chart(&tracks, &salt_note))?;
            }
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
                emit_json(&serde_json::Value::Object(out))?;
            }
            Ok(ExitCode::SUCCESS)
        }
        BenchCmd::Env {
            beams,
            scenario,
            steps,
            runs,
            png,
        } => bench_env(&beams, &scenario, steps, runs, png.as_deref(), json),
        BenchCmd::Decision {
            scenario,
            episodes,
            record,
            png,
        } => {
            let sc = load_scenario(&scenario)?;
            let cfg = Config::default();
            // Re-plans handed back after the decision, as relaxd runs them (on its blocking
            // pool, off the decision loop): a lockstep flight otherwise runs them inside it.
            let opts = LockstepOptions {
                time_decisions: true,
                replan_latency: Some(std::time::Duration::ZERO),
                record: record.map(|dir| relax::recorder::RecorderOptions {
                    target: relax::recorder::Target::Directory(dir),
                    ..relax::recorder::RecorderOptions::from_config(
                        &cfg.recorder,
                        relax::recorder::SinkMode::Lossy,
                    )
                }),
                ..Default::default()
            };
            let mut all = Vec::new();
            let mut replans = Vec::new();
            let mut dropped = 0;
            for seed in 0..episodes {
                let policy = Flight::policy_from_config(&cfg)?;
                let planner = Some(survey_planner(&sc, &cfg)?);
                let run = run_mission(sc.clone(), seed, cfg.clone(), policy, planner, &opts);
                all.extend(run.decision_ns);
                replans.extend(run.replan_ns);
                match run.recording {
                    Some(Ok(s)) => dropped += s.dropped,
                    Some(Err(e)) => bail!("{e}"),
                    None => {}
                }
            }
            if opts.record.is_some() {
                // Simulated time outruns the writer: a real-time flight drops nothing.
                println!("recorded: {dropped} records dropped on a full queue");
            }
            all.sort_unstable();
            replans.sort_unstable();
            let p50 = percentile(&all, 0.5) / 1e3;
            let p99 = percentile(&all, 0.99) / 1e3;
            let max = all.last().copied().unwrap_or(0) as f64 / 1e3;
            let r50 = percentile(&replans, 0.5) / 1e6;
            let r99 = percentile(&replans, 0.99) / 1e6;
            let rmax = replans.last().copied().unwrap_or(0) as f64 / 1e6;
            println!("| what | count | p50 | p99 | max |");
            println!("|---|---|---|---|---|");
            println!(
                "| scan -> setpoint (baseline, {}) | {} | {:.2} us | {:.2} us | {:.2} us |",
                sc.name,
                all.len(),
                p50,
                p99,
                max
            );
            println!(
                "| in-flight re-plan ({}, {}) | {} | {:.2} ms | {:.2} ms | {:.2} ms |",
                cfg.planning.planner,
                sc.name,
                replans.len(),
                r50,
                r99,
                rmax
            );
            println!("{}", target_line("re-plan p99", r99, 5.0, false, "ms"));
            if let Some(path) = png {
                write_chart(&path, &decision_chart(&sc.name, &cfg, &all, &replans))?;
            }
            if json {
                emit_json(&serde_json::json!({
                    "decisions": all.len(), "p50_us": p50, "p99_us": p99, "max_us": max,
                    "replans": replans.len(), "replan_p50_ms": r50, "replan_p99_ms": r99,
                    "replan_max_ms": rmax,
                }))?;
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// PX4's horizontal position error against the distance flown so far, over the airborne part
/// of a flight (the window [`relax::sim::survey::score_estimate`] scores), a point every 0.25 m.
fn error_by_distance(run: &relax::sim::lockstep::LockstepRun) -> Vec<[f64; 2]> {
    let window = 10.0..run.report.time_s - 15.0;
    let (mut flown, mut last) = (0.0, None::<[f64; 2]>);
    let mut points: Vec<[f64; 2]> = Vec::new();
    for ((t, truth), (_, estimate)) in run.truth.iter().zip(&run.px4_estimate) {
        if let Some([x, y]) = last {
            flown += (truth.x - x).hypot(truth.y - y);
        }
        last = Some([truth.x, truth.y]);
        let error = (estimate.x - truth.x).hypot(estimate.y - truth.y);
        if window.contains(&t.as_secs_f64()) && points.last().is_none_or(|p| flown - p[0] >= 0.25) {
            points.push([flown, error]);
        }
    }
    points
}

/// `bench slam --png`: each GPS-denied flight's error against the distance flown (the ones
/// not flown in their own colour) and the median over the flights in 1 m bins.
fn gps_denied_chart(tracks: &[(bool, Vec<[f64; 2]>)], salt_note: &str) -> Chart {
    let flown = tracks.iter().filter(|(f, _)| *f).count();
    let mut chart = Chart::new(
        format!(
            "GPS-denied circuit (arena, lockstep{salt_note}): {flown} of {} flights flown",
            tracks.len()
        ),
        "distance flown (m)",
        "PX4's position error (m)",
    );
    // The flights not flown last, on top of the others.
    let (ok, failed): (Vec<_>, Vec<_>) = tracks.iter().partition(|(f, _)| *f);
    for (k, (_, points)) in ok.iter().enumerate() {
        chart.series.push(Series {
            label: (k == 0).then(|| format!("each flight flown ({flown})")),
            points: points.clone(),
            colour: [185, 185, 185],
            width_px: 1.0,
            markers: false,
        });
    }
    for (k, (_, points)) in failed.iter().enumerate() {
        chart.series.push(Series {
            label: (k == 0).then(|| format!("not flown ({})", failed.len())),
            points: points.clone(),
            colour: CHART_COLOURS[1],
            width_px: 2.0,
            markers: false,
        });
    }
    // Per flight the mean error in each metre, then the median over the flights that got there
    // (a bin reached by fewer than half of them is left out).
    let mut bins: Vec<Vec<f64>> = Vec::new();
    for (_, points) in tracks {
        let mut sums: Vec<(f64, usize)> = Vec::new();
        for p in points {
            let b = p[0] as usize;
            if sums.len() <= b {
                sums.resize(b + 1, (0.0, 0));
            }
            sums[b].0 += p[1];
            sums[b].1 += 1;
        }
        if bins.len() < sums.len() {
            bins.resize(sums.len(), Vec::new());
        }
        for (b, (sum, n)) in sums.into_iter().enumerate() {
            if n > 0 {
                bins[b].push(sum / n as f64);
            }
        }
    }
    let median: Vec<[f64; 2]> = bins
        .iter_mut()
        .enumerate()
        .filter(|(_, v)| 2 * v.len() >= tracks.len() && !v.is_empty())
        .map(|(b, v)| {
            v.sort_by(f64::total_cmp);
            [b as f64 + 0.5, v[v.len() / 2]]
        })
        .collect();
    chart.series.push(Series {
        markers: false,
        width_px: 3.0,
        ..Series::new("median over the flights", median, CHART_COLOURS[0])
    });
    chart
}

/// `bench decision --png`: the share of re-plans and of decisions done within a latency
/// budget, on a log axis from microseconds to seconds.
fn decision_chart(scenario: &str, cfg: &Config, decisions: &[u64], replans: &[u64]) -> Chart {
    let mut chart = Chart::new(
        format!(
            "Decision and re-plan latency ({scenario}, {} decisions, {} re-plans)",
            decisions.len(),
            replans.len()
        ),
        "latency budget (ms)",
        "done within the budget (%)",
    );
    chart.x = ChartAxis::log("latency budget (ms)");
    chart.y.range = Some([0.0, 100.0]);
    chart.series.push(Series {
        markers: false,
        ..Series::new(
            "scan -> setpoint (navigator + policy)",
            within_budget(decisions),
            CHART_COLOURS[0],
        )
    });
    chart.series.push(Series {
        markers: false,
        ..Series::new(
            format!("in-flight re-plan ({})", cfg.planning.planner),
            within_budget(replans),
            CHART_COLOURS[1],
        )
    });
    chart.guides.push(Guide {
        vertical: true,
        at: 5.0,
        label: "re-plan target, p99 5 ms".into(),
        colour: CHART_COLOURS[2],
    });
    chart.guides.push(Guide {
        vertical: true,
        at: cfg.mission.replan.deadline_s * 1e3,
        label: format!("re-plan deadline {} s", cfg.mission.replan.deadline_s),
        colour: CHART_COLOURS[6],
    });
    chart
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_share_within_a_budget_steps_up_at_each_duration() {
        // Four durations of 1-4 ms: a quarter more at each.
        let ns = [1_000_000, 2_000_000, 3_000_000, 4_000_000];
        let points = within_budget(&ns);
        assert_eq!(
            points,
            [
                [1.0, 0.0],
                [1.0, 25.0],
                [2.0, 25.0],
                [2.0, 50.0],
                [3.0, 50.0],
                [3.0, 75.0],
                [4.0, 75.0],
                [4.0, 100.0]
            ]
        );
        // Many durations: at most about 400 steps, still ending at the longest and at 100%.
        let many: Vec<u64> = (1..=10_000).map(|k| k * 1_000).collect();
        let points = within_budget(&many);
        assert!(points.len() <= 2 * 401, "{}", points.len());
        assert_eq!(points.last(), Some(&[10.0, 100.0]));
        assert!(within_budget(&[]).is_empty());
    }

    #[test]
    fn the_gps_denied_chart_draws_each_flight_and_their_median() {
        // Three flights flown with errors 0.1, 0.3 and 0.2 m over 0-5 m, one not flown.
        let flight = |e: f64, n: usize| (0..n).map(|k| [k as f64 * 0.5, e]).collect::<Vec<_>>();
        let tracks = vec![
            (true, flight(0.1, 10)),
            (true, flight(0.3, 10)),
            (false, flight(0.9, 4)),
            (true, flight(0.2, 10)),
        ];
        let chart = gps_denied_chart(&tracks, "");
        assert_eq!(chart.series.len(), 5);
        let labels: Vec<&str> = chart
            .series
            .iter()
            .filter_map(|s| s.label.as_deref())
            .collect();
        assert_eq!(
            labels,
            [
                "each flight flown (3)",
                "not flown (1)",
                "median over the flights"
            ]
        );
        // The not-flown flight is drawn after (over) the flown ones.
        assert_eq!(chart.series[3].colour, CHART_COLOURS[1]);
        // The median: 0.3 m in the first two metres (all four flights), 0.2 m after (the three
        // that got there); each point at its bin's middle.
        let median = &chart.series[4].points;
        assert_eq!(median.len(), 5);
        assert_eq!(median[0], [0.5, 0.3]);
        assert_eq!(median[1], [1.5, 0.3]);
        assert_eq!(median[2], [2.5, 0.2]);
        assert!(relax::sim::render::render_chart(&chart).is_ok());
    }
}
