//! `relax eval`: lockstep SITL episodes per policy row, as a table (and JSON).

use anyhow::{Context, Result, bail};
use relax::config::Config;
use relax::policy::{
    ACTIONS, Action, DirectPolicy, Observation, OnnxEngine, Policy, QNetwork, QNetworkPolicy,
    ReactiveBaseline,
};
use relax::sim::lockstep::{LockstepOptions, ShieldTally, run_mission};
use relax::sim::report::{MissionReport, SimOutcome};
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::{Arc, Mutex};
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// Scenario name or path.
    #[arg(long, default_value = "farm", value_parser = super::scenario_arg)]
    scenario: String,
    /// Number of episodes per row (seeds seed..seed+episodes), >= 1.
    #[arg(long, default_value_t = 20, allow_negative_numbers = true,
          value_parser = clap::value_parser!(u64).range(1..))]
    episodes: u64,
    /// First seed.
    #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
    seed: u64,
    /// Config file for the daemon core.
    #[arg(long)]
    config: Option<PathBuf>,
    /// `relax --json`: the rows as one JSON array, the only stdout line.
    #[arg(skip)]
    json: bool,
    /// Fly straight for the target instead of along the path planned on the survey map.
    #[arg(long)]
    no_plan: bool,
    /// A row: `POLICY[+shield]`, POLICY one of `direct` (the planned path alone), `baseline`,
    /// `config` (the config's `[policy]`), `onnx:PATH` (engine `auto`), `onnx-tract:PATH` (tract
    /// for every decision), `qnet:PATH` (the trainer's JSON).
    /// Without `+shield` the shield is off. Repeatable; default: the config's policy as
    /// configured. `--rows paper` gives the five rows of the issue.
    #[arg(long = "policy", value_parser = policy_spec_arg)]
    policies: Vec<String>,
    /// A preset of rows, after any --policy rows.
    #[arg(long, value_enum)]
    rows: Option<Rows>,
    /// Episodes run in parallel (results do not depend on it), >= 1.
    #[arg(long, default_value_t = 2, allow_negative_numbers = true,
          value_parser = clap::value_parser!(u16).range(1..))]
    threads: u16,
    /// Every in-flight re-plan takes this long, seconds of simulated time, and runs off the
    /// decision loop as relaxd runs it (the old route flown meanwhile): a slower computer.
    /// Default: re-plans take no time.
    #[arg(long, value_name = "SECONDS", value_parser = super::cli::non_negative,
          allow_negative_numbers = true)]
    replan_latency: Option<f64>,
    /// The SITL lidar's noise salt (decimal or 0x hex): the default is the noise the
    /// navigator's settings were chosen on, another gives the same episodes with fresh lidar
    /// noise.
    #[arg(long, value_parser = super::parse_u64_hex, default_value_t = relax::sim::sitl::LIDAR_SALT,
          allow_negative_numbers = true)]
    lidar_salt: u64,
    /// The stand-in estimator's heading error: the stationary standard deviation of a
    /// Gauss-Markov wander of PX4's yaw from takeoff on, degrees (each episode its own draw).
    /// Default 0, the true heading. Real PX4 v1.16 (SIH) flew the farm 3-19 degrees RMS off
    /// its true heading.
    #[arg(long, value_name = "DEGREES", default_value_t = 0.0,
          value_parser = super::cli::non_negative, allow_negative_numbers = true)]
    heading_error_deg: f64,
    /// Correlation time of that heading wander, seconds, > 0.
    #[arg(long, value_name = "SECONDS", default_value_t = 20.0,
          value_parser = super::cli::positive, allow_negative_numbers = true)]
    heading_error_tau_s: f64,
}

/// `relax eval --rows`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Rows {
    /// The five rows: direct, baseline, onnx:models/dqn.onnx, onnx:models/d3qn.onnx,
    /// onnx:models/d3qn.onnx+shield.
    Paper,
}

/// The forms a `--policy` row takes (its `+shield` suffix aside).
const POLICY_FORMS: &str = "direct, baseline, config, onnx:PATH, onnx-tract:PATH, qnet:PATH";

/// `--policy`: the form of the spec judged at once (the model files are read before the first
/// episode).
fn policy_spec_arg(spec: &str) -> std::result::Result<String, String> {
    let p = spec.strip_suffix("+shield").unwrap_or(spec);
    let known = matches!(p, "direct" | "baseline" | "config")
        || ["onnx:", "onnx-tract:", "qnet:"]
            .iter()
            .any(|pre| p.strip_prefix(pre).is_some_and(|path| !path.is_empty()));
    if known {
        Ok(spec.to_string())
    } else {
        Err(format!(
            "expected POLICY[+shield], POLICY one of {POLICY_FORMS}"
        ))
    }
}

/// The heading wander's smoothing, seconds ([`relax::sim::px4::Px4Sim::yaw_error_smooth_s`]):
/// with it the wander steps by about 0.3 degree per revolution at 20 degrees, as PX4's did.
const HEADING_ERROR_SMOOTH_S: f64 = 3.0;

/// One episode's options: the stand-in's heading wander drawn from the episode's seed, so
/// that episodes do not share one error history.
fn episode_options(common: &LockstepOptions, seed: u64) -> LockstepOptions {
    let mut o = common.clone();
    o.px4_sim.yaw_error_seed = seed ^ 0x6865_6164_696e_6700;
    o
}

/// A policy that times every call.
struct Timed {
    inner: Box<dyn Policy>,
    ns: Arc<Mutex<Vec<u64>>>,
}

impl Policy for Timed {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn act(&mut self, obs: &Observation) -> Action {
        let t = Instant::now();
        let a = self.inner.act(obs);
        self.push(t);
        a
    }
    fn preferences(&mut self, obs: &Observation) -> [f32; ACTIONS] {
        let t = Instant::now();
        let p = self.inner.preferences(obs);
        self.push(t);
        p
    }
    fn reset(&mut self) {
        self.inner.reset()
    }
}

impl Timed {
    fn push(&self, t: Instant) {
        let ns = t.elapsed().as_nanos() as u64;
        if let Ok(mut v) = self.ns.lock() {
            v.push(ns);
        }
    }
}

/// Builds a row's policy from its spec; `cfg` supplies `config` and the baseline's options.
/// `announce` says on stderr which engine runs an ONNX model.
pub fn policy_from_spec(spec: &str, cfg: &Config, announce: bool) -> Result<Box<dyn Policy>> {
    Ok(match spec {
        "direct" => Box::new(DirectPolicy),
        "baseline" => Box::new(ReactiveBaseline::new(cfg.policy.baseline.clone())),
        "config" => relax::flight::Flight::policy_from_config(cfg)?,
        s if s.starts_with("qnet:") => {
            let path = &s[5..];
            let text = std::fs::read_to_string(path).with_context(|| format!("reading {path}"))?;
            let net: QNetwork =
                serde_json::from_str(&text).with_context(|| format!("in {path}"))?;
            Box::new(
                QNetworkPolicy::new(net, format!("qnet:{path}"))
                    .with_context(|| path.to_string())?,
            )
        }
        s if s.starts_with("onnx:") || s.starts_with("onnx-tract:") => {
            let (path, engine) = match s.strip_prefix("onnx-tract:") {
                Some(p) => (p, OnnxEngine::Tract),
                None => (&s[5..], OnnxEngine::Auto),
            };
            let p = relax::policy::onnx::OnnxPolicy::load_with(std::path::Path::new(path), engine)?;
            if announce {
                eprintln!("note: {path} runs on the {} engine", p.engine());
            }
            Box::new(p)
        }
        other => bail!("--policy {other:?} is not known (known: {POLICY_FORMS})"),
    })
}

struct Row {
    name: String,
    reports: Vec<MissionReport>,
    /// The shield's work summed over the row's episodes.
    shield: ShieldTally,
    /// The least clearance flown in any of the row's episodes, metres.
    min_clearance_m: f64,
    infer_ns: Vec<u64>,
}

/// One evaluated episode: its seed, the judge's report, the shield's tally and the least
/// clearance flown.
type Episode = (u64, MissionReport, ShieldTally, f64);

fn percentile_us(sorted: &[u64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i] as f64 / 1000.0
}

pub fn eval(mut args: EvalArgs, json: bool) -> Result<ExitCode> {
    args.json = json;
    let scenario = super::load_scenario(&args.scenario)?;
    let cfg = super::load_config(&args.config)?;
    let mut specs = args.policies.clone();
    match args.rows {
        None => {}
        Some(Rows::Paper) => specs.extend(
            [
                "direct",
                "baseline",
                "onnx:models/dqn.onnx",
                "onnx:models/d3qn.onnx",
                "onnx:models/d3qn.onnx+shield",
            ]
            .map(String::from),
        ),
    }
    if specs.is_empty() {
        specs.push(if cfg.navigator.shield_m > 0.0 {
            "config+shield".into()
        } else {
            "config".into()
        });
    }
    let planner = if args.no_plan {
        None
    } else {
        Some(super::survey_planner(&scenario, &cfg)?)
    };
    let mut lockstep = LockstepOptions {
        replan_latency: args.replan_latency.map(std::time::Duration::from_secs_f64),
        lidar_salt: args.lidar_salt,
        ..LockstepOptions::default()
    };
    lockstep.px4_sim.yaw_error_sigma_rad = args.heading_error_deg.to_radians();
    lockstep.px4_sim.yaw_error_tau_s = args.heading_error_tau_s;
    lockstep.px4_sim.yaw_error_in_flight_only = true;
    lockstep.px4_sim.yaw_error_smooth_s = HEADING_ERROR_SMOOTH_S;
    let mut rows = Vec::new();
    for spec in &specs {
        let (pspec, shield) = match spec.strip_suffix("+shield") {
            Some(p) => (p, true),
            None => (spec.as_str(), false),
        };
        let mut row_cfg = cfg.clone();
        if !shield {
            row_cfg.navigator.shield_m = 0.0;
        } else if row_cfg.navigator.shield_m <= 0.0 {
            row_cfg.navigator.shield_m = relax::navigator::NavigatorOptions::default().shield_m;
        }
        // Fail before any episode if the policy cannot be built.
        let probe = policy_from_spec(pspec, &row_cfg, true)?;
        let name = format!("{}{}", probe.name(), if shield { " + shield" } else { "" });
        drop(probe);
        eprintln!("== {name}: {} episodes", args.episodes);
        let ns = Arc::new(Mutex::new(Vec::new()));
        let lockstep = &lockstep;
        let seeds: Vec<u64> = (args.seed..args.seed + args.episodes).collect();
        let threads = usize::from(args.threads);
        let results: Vec<Result<Episode>> = std::thread::scope(|sc| {
            let handles: Vec<_> = (0..threads)
                .map(|t| {
                    let seeds = &seeds;
                    let row_cfg = &row_cfg;
                    let scenario = &scenario;
                    let planner = &planner;
                    let ns = ns.clone();
                    sc.spawn(move || -> Vec<Result<Episode>> {
                        seeds
                            .iter()
                            .skip(t)
                            .step_by(threads)
                            .map(|&seed| {
                                let policy = Timed {
                                    inner: policy_from_spec(pspec, row_cfg, false)?,
                                    ns: ns.clone(),
                                };
                                let run = run_mission(
                                    scenario.clone(),
                                    seed,
                                    row_cfg.clone(),
                                    Box::new(policy),
                                    planner.clone(),
                                    &episode_options(lockstep, seed),
                                );
                                Ok((seed, run.report, run.shield, run.min_clearance_m))
                            })
                            .collect()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| {
                    h.join().unwrap_or_else(|_| {
                        vec![Err(anyhow::anyhow!("an evaluation thread panicked"))]
                    })
                })
                .collect()
        });
        let mut reports = Vec::new();
        for r in results {
            reports.push(r?);
        }
        reports.sort_by_key(|(s, ..)| *s);
        for (_, r, ..) in &reports {
            if r.outcome != SimOutcome::Reached {
                eprintln!("  {}", r.summary());
            }
        }
        let mut shield = ShieldTally::default();
        for (_, _, t, _) in &reports {
            shield += *t;
        }
        let min_clearance_m = reports
            .iter()
            .map(|(.., c)| *c)
            .fold(f64::INFINITY, f64::min);
        let mut infer_ns = ns.lock().map(|v| v.clone()).unwrap_or_default();
        infer_ns.sort_unstable();
        rows.push(Row {
            name,
            reports: reports.into_iter().map(|(_, r, ..)| r).collect(),
            shield,
            min_clearance_m,
            infer_ns,
        });
    }
    print_rows(&rows, args.json)?;
    Ok(ExitCode::SUCCESS)
}

fn print_rows(rows: &[Row], json: bool) -> Result<()> {
    println!();
    println!(
        "| policy | episodes | success | collision | missed | timeout | mean time (s) | path / optimal | shield overrides / 100 decisions | least clearance (m) | infer p50 (us) | infer p99 (us) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut out = Vec::new();
    for row in rows {
        let n = row.reports.len().max(1) as f64;
        let count =
            |o: SimOutcome| row.reports.iter().filter(|r| r.outcome == o).count() as f64 / n;
        let reached: Vec<&MissionReport> = row
            .reports
            .iter()
            .filter(|r| r.outcome == SimOutcome::Reached)
            .collect();
        let mean = |f: &dyn Fn(&MissionReport) -> f64| {
            if reached.is_empty() {
                f64::NAN
            } else {
                reached.iter().map(|r| f(r)).sum::<f64>() / reached.len() as f64
            }
        };
        let path_ratio = mean(&|r| r.path_m / r.optimal_m.max(1e-9));
        let mean_time = mean(&|r| r.time_s);
        let (p50, p99) = (
            percentile_us(&row.infer_ns, 0.5),
            percentile_us(&row.infer_ns, 0.99),
        );
        println!(
            "| {} | {} | {:.1}% | {:.1}% | {:.1}% | {:.1}% | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
            row.name,
            row.reports.len(),
            100.0 * count(SimOutcome::Reached),
            100.0 * count(SimOutcome::Collided),
            100.0 * count(SimOutcome::Missed),
            100.0 * count(SimOutcome::Timeout),
            mean_time,
            path_ratio,
            row.shield.overrides_per_100(),
            row.min_clearance_m,
            p50,
            p99
        );
        out.push(serde_json::json!({
            "name": row.name,
            "episodes": row.reports.len(),
            "success_rate": count(SimOutcome::Reached),
            "collision_rate": count(SimOutcome::Collided),
            "missed_rate": count(SimOutcome::Missed),
            "timeout_rate": count(SimOutcome::Timeout),
            "path_ratio": path_ratio,
            "decisions": row.shield.decisions,
            "shield_replaced": row.shield.replaced,
            "shield_held": row.shield.held,
            "shield_overrides_per_100": row.shield.overrides_per_100(),
            "min_clearance_m": row.min_clearance_m,
            "mean_time_s": mean_time,
            "infer_p50_us": p50,
            "infer_p99_us": p99,
        }));
    }
    if json {
        super::emit_json(&out)?;
    }
    Ok(())
}
