//! `relax train`: the D3QN/DQN trainer with a progress bar, checkpoints and a model card.

use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use relax::policy::QNetwork;
use relax::rl::env::EnvConfig;
use relax::rl::trainer::{Algorithm, Stage, TrainConfig, Trained, Trainer, evaluate_in_env};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The flags a resumed run takes from its checkpoint instead.
const NOT_WITH_RESUME: [&str; 8] = [
    "algorithm",
    "seed",
    "episodes",
    "scenario",
    "finetune_episodes",
    "finetune_scenario",
    "config",
    "checkpoint_dir",
];

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// The algorithm [default: the config's, else d3qn].
    #[arg(long, value_enum)]
    algorithm: Option<AlgorithmArg>,
    /// Seed of the run (network init, exploration, episodes) [default: the config's, else 0].
    #[arg(long, allow_negative_numbers = true)]
    seed: Option<u64>,
    /// Episodes in the training scenario (Table III: 500) [default: 500]. Any of the four stage
    /// flags replaces the config's stages with these two.
    #[arg(long, allow_negative_numbers = true)]
    episodes: Option<u64>,
    /// Training scenario [default: train].
    #[arg(long, value_parser = super::scenario_arg)]
    scenario: Option<String>,
    /// Episodes of fine-tuning after training (0: none) [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    finetune_episodes: Option<u64>,
    /// Fine-tuning scenario [default: finetune]. Only with --finetune-episodes.
    #[arg(long, requires = "finetune_episodes", value_parser = super::scenario_arg)]
    finetune_scenario: Option<String>,
    /// A TOML file with a full `TrainConfig`; the flags above, where given, override its
    /// algorithm, seed and stages.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where the model goes: `NAME.onnx`, with the model card `NAME.md` beside it.
    #[arg(long, default_value = "out/model.onnx")]
    out: PathBuf,
    /// Checkpoint directory (default: `<out>.train/`).
    #[arg(long)]
    checkpoint_dir: Option<PathBuf>,
    /// Resume the run checkpointed in this directory: its configuration, seed and stages are
    /// the checkpoint's, so not with the flags that set them.
    #[arg(long, conflicts_with_all = NOT_WITH_RESUME)]
    resume: Option<PathBuf>,
    /// Greedy evaluation episodes in the fine-tuning (or training) scenario after training.
    #[arg(long, default_value_t = 200, allow_negative_numbers = true)]
    eval_episodes: u64,
}

/// `--algorithm`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
enum AlgorithmArg {
    /// The paper's dueling double DQN.
    D3qn,
    /// Its plain DQN baseline.
    Dqn,
}

fn load_train_config(path: &Option<PathBuf>) -> Result<TrainConfig> {
    match path {
        None => Ok(TrainConfig::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("reading training config {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("in training config {}", p.display()))
        }
    }
}

/// The flags given on the command line over the config's algorithm, seed and stages.
fn apply_flags(cfg: &mut TrainConfig, args: &TrainArgs) -> Result<()> {
    if let Some(a) = args.algorithm {
        cfg.algorithm = match a {
            AlgorithmArg::D3qn => Algorithm::D3qn,
            AlgorithmArg::Dqn => Algorithm::Dqn,
        };
    }
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    let stage_flags = args.episodes.is_some()
        || args.scenario.is_some()
        || args.finetune_episodes.is_some()
        || args.finetune_scenario.is_some();
    if stage_flags {
        cfg.stages = vec![Stage {
            scenario: args.scenario.clone().unwrap_or_else(|| "train".into()),
            episodes: args.episodes.unwrap_or(500),
        }];
        let finetune = args.finetune_episodes.unwrap_or(0);
        if finetune > 0 {
            cfg.stages.push(Stage {
                scenario: args
                    .finetune_scenario
                    .clone()
                    .unwrap_or_else(|| "finetune".into()),
                episodes: finetune,
            });
        }
    }
    Ok(())
}

pub fn train(args: TrainArgs, json: bool) -> Result<ExitCode> {
    let mut command = std::env::args().collect::<Vec<_>>().join(" ");
    if args.resume.is_some() {
        // A resumed run keeps the command that started it (from the card of the first run).
        let card = std::fs::read_to_string(args.out.with_extension("md")).unwrap_or_default();
        if let Some(first) = card
            .lines()
            .find_map(|l| l.strip_prefix("- training command: `"))
            .and_then(|l| l.split('`').next())
        {
            command = format!("{first}` (resumed with `{command}");
        }
    }
    let ck_dir = args
        .checkpoint_dir
        .clone()
        .unwrap_or_else(|| args.out.with_extension("train"));
    let mut trainer = if let Some(dir) = &args.resume {
        Trainer::resume(dir).with_context(|| format!("resuming from {}", dir.display()))?
    } else {
        let mut cfg = load_train_config(&args.config)?;
        apply_flags(&mut cfg, &args)?;
        Trainer::new(cfg, Some(ck_dir.clone()))?
    };
    let cfg = trainer.config().clone();
    let total: u64 = cfg.stages.iter().map(|s| s.episodes).sum();
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} ep  {msg}")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let mut last_log = 0;
    let trained = trainer.run(|p| {
        bar.set_position(p.episodes);
        let msg = format!(
            "stage {} step {} eps {:.2} return {:.0} success {:.0}% collision {:.0}% loss {:.4}",
            p.stage,
            p.steps,
            p.epsilon,
            p.recent.mean_return,
            100.0 * p.recent.success_rate(),
            100.0 * p.recent.collisions as f64 / p.recent.episodes.max(1) as f64,
            p.loss
        );
        bar.set_message(msg.clone());
        // Plain lines too, every 100 episodes, for logs and non-terminals.
        if bar.is_hidden() && p.episodes >= last_log + 100 {
            last_log = p.episodes;
            eprintln!("{}/{} ep  {msg}", p.episodes, p.total_episodes);
        }
    })?;
    bar.finish();
    let eval_scenario = cfg
        .stages
        .last()
        .map(|s| s.scenario.clone())
        .unwrap_or_default();
    let eval_cfg = EnvConfig {
        scenario: eval_scenario.clone(),
        ..cfg.env.clone()
    };
    let greedy = evaluate_in_env(
        &trained.network,
        &eval_cfg,
        args.eval_episodes,
        1_000_003,
        cfg.shield_in_training,
    )?;
    println!(
        "trained {} in {:.0} s: {} episodes, {} steps, {} updates; greedy in {}: {:.1}% reached, {:.1}% collisions over {} episodes",
        cfg.algorithm.name(),
        trained.elapsed_s,
        trained.episodes,
        trained.steps,
        trained.updates,
        eval_scenario,
        100.0 * greedy.success_rate(),
        100.0 * greedy.collisions as f64 / greedy.episodes.max(1) as f64,
        greedy.episodes
    );
    write_model(
        &args.out,
        &trained,
        &cfg,
        &command,
        &greedy_line(&greedy, &eval_scenario, cfg.shield_in_training),
    )?;
    if json {
        let n = greedy.episodes.max(1) as f64;
        super::emit_json(&serde_json::json!({
            "algorithm": cfg.algorithm.name(),
            "seconds": trained.elapsed_s,
            "episodes": trained.episodes,
            "steps": trained.steps,
            "updates": trained.updates,
            "eval": {
                "scenario": eval_scenario,
                "episodes": greedy.episodes,
                "success_rate": greedy.success_rate(),
                "collision_rate": greedy.collisions as f64 / n,
                "timeout_rate": greedy.timeouts as f64 / n,
                "shield": cfg.shield_in_training,
            },
            "onnx": args.out.display().to_string(),
            "qnet": args.out.with_extension("qnet.json").display().to_string(),
            "card": args.out.with_extension("md").display().to_string(),
        }))?;
    }
    Ok(ExitCode::SUCCESS)
}

fn greedy_line(g: &relax::rl::trainer::EpisodeStats, scenario: &str, shield: bool) -> String {
    format!(
        "{:.1}% reached, {:.1}% collisions, {:.1}% timeouts over {} greedy episodes of `{scenario}` in the training environment ({})",
        100.0 * g.success_rate(),
        100.0 * g.collisions as f64 / g.episodes.max(1) as f64,
        100.0 * g.timeouts as f64 / g.episodes.max(1) as f64,
        g.episodes,
        if shield {
            "behind the shield"
        } else {
            "no shield"
        }
    )
}

/// Writes the network (JSON beside the ONNX) and its model card.
fn write_model(
    out: &Path,
    trained: &Trained,
    cfg: &TrainConfig,
    command: &str,
    greedy: &str,
) -> Result<()> {
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let json = out.with_extension("qnet.json");
    write_atomic(&json, serde_json::to_string(&trained.network)?.as_bytes())?;
    let mut extra = std::collections::BTreeMap::new();
    extra.insert("measured".to_string(), greedy.to_string());
    let meta = relax::policy::ModelMeta {
        algorithm: cfg.algorithm.name().into(),
        command: command.into(),
        seed: Some(cfg.seed),
        train_seconds: Some(trained.elapsed_s),
        train_steps: Some(trained.steps),
        episodes: Some(trained.episodes),
        git_revision: option_env!("RELAX_GIT_REV").unwrap_or_default().into(),
        created: String::new(),
        extra,
    };
    relax::policy::write_onnx(out, &trained.network, &meta)
        .with_context(|| format!("writing {}", out.display()))?;
    let card = out.with_extension("md");
    write_atomic(
        &card,
        model_card(out, &trained.network, trained, cfg, command, greedy).as_bytes(),
    )?;
    eprintln!(
        "wrote {}, {} and {}",
        out.display(),
        json.display(),
        card.display()
    );
    Ok(())
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming to {}", path.display()))
}

fn model_card(
    out: &Path,
    net: &QNetwork,
    t: &Trained,
    cfg: &TrainConfig,
    command: &str,
    greedy: &str,
) -> String {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let shape: Vec<String> = std::iter::once(relax::policy::OBS_LEN.to_string())
        .chain(net.layers.iter().map(|l| l.outputs.to_string()))
        .collect();
    let stages: Vec<String> = cfg
        .stages
        .iter()
        .map(|s| format!("{} episodes in `{}`", s.episodes, s.scenario))
        .collect();
    format!(
        "# {name}\n\n\
         - algorithm: {alg}\n\
         - layout version: {lv} (observation `[x_d, y_d, z_d, d_0..d_7]`, 8 actions; see `src/policy`)\n\
         - network: {shape} (dense + ReLU; dueling combine and input scale folded into the layers)\n\
         - training command: `{command}`\n\
         - seed: {seed}\n\
         - stages: {stages}\n\
         - training: {steps} environment steps, {updates} updates, {eps} episodes, {time:.0} s wall clock\n\
         - last 100 training episodes (with exploration): {succ:.0}% reached\n\
         - measured after training: {greedy}\n\n\
         Hyperparameters (the trainer's `TrainConfig`, TOML):\n\n```toml\n{toml}```\n",
        alg = cfg.algorithm.name(),
        lv = net.layout_version,
        shape = shape.join("-"),
        seed = cfg.seed,
        stages = stages.join(", then "),
        steps = t.steps,
        updates = t.updates,
        eps = t.episodes,
        time = t.elapsed_s,
        succ = 100.0 * t.recent.success_rate(),
        toml = toml::to_string(cfg).unwrap_or_default(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser, Debug)]
    struct Cli {
        #[command(flatten)]
        args: TrainArgs,
    }

    fn parse(argv: &[&str]) -> TrainArgs {
        Cli::try_parse_from(std::iter::once("train").chain(argv.iter().copied()))
            .expect("valid flags")
            .args
    }

    /// A config of three stages, seed 9, DQN.
    fn three_stages() -> TrainConfig {
        let mut cfg = TrainConfig {
            algorithm: Algorithm::Dqn,
            seed: 9,
            ..TrainConfig::default()
        };
        cfg.stages = ["train", "arena", "finetune"]
            .iter()
            .map(|s| Stage {
                scenario: (*s).into(),
                episodes: 100,
            })
            .collect();
        cfg
    }

    #[test]
    fn a_config_keeps_its_stages_seed_and_algorithm_unless_a_flag_is_given() {
        let mut cfg = three_stages();
        apply_flags(&mut cfg, &parse(&["--config", "x.toml"])).unwrap();
        assert_eq!(cfg, three_stages());

        let mut cfg = three_stages();
        apply_flags(&mut cfg, &parse(&["--seed", "4", "--algorithm", "d3qn"])).unwrap();
        assert_eq!((cfg.seed, cfg.algorithm), (4, Algorithm::D3qn));
        assert_eq!(cfg.stages, three_stages().stages);
    }

    #[test]
    fn any_stage_flag_replaces_the_stages_with_the_flags_and_their_defaults() {
        let mut cfg = three_stages();
        apply_flags(&mut cfg, &parse(&["--finetune-episodes", "40"])).unwrap();
        let want = vec![
            Stage {
                scenario: "train".into(),
                episodes: 500,
            },
            Stage {
                scenario: "finetune".into(),
                episodes: 40,
            },
        ];
        assert_eq!(cfg.stages, want);
        assert_eq!(cfg.seed, 9, "the seed is not a stage flag");

        let mut cfg = three_stages();
        apply_flags(
            &mut cfg,
            &parse(&["--episodes", "7", "--scenario", "arena"]),
        )
        .unwrap();
        assert_eq!(
            cfg.stages,
            vec![Stage {
                scenario: "arena".into(),
                episodes: 7,
            }]
        );
    }

    #[test]
    fn an_unknown_algorithm_is_refused_naming_the_known_ones() {
        let e = Cli::try_parse_from(["train", "--algorithm", "ppo"]).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("'ppo'") && text.contains("d3qn") && text.contains("dqn"),
            "{text}"
        );
    }

    #[test]
    fn resume_refuses_the_flags_it_would_ignore() {
        for flag in [
            &["--seed", "3"][..],
            &["--algorithm", "dqn"],
            &["--episodes", "5"],
            &["--config", "x.toml"],
            &["--checkpoint-dir", "ck"],
        ] {
            let argv = ["train", "--resume", "ck"].iter().chain(flag.iter());
            let e = Cli::try_parse_from(argv).unwrap_err();
            assert_eq!(
                e.kind(),
                clap::error::ErrorKind::ArgumentConflict,
                "{flag:?}: {e}"
            );
        }
        assert!(Cli::try_parse_from(["train", "--resume", "ck", "--eval-episodes", "3"]).is_ok());
    }
}
