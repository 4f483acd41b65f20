//! The conventions every `relax` command shares: its exit statuses, usage errors, the `--json`
//! stdout and the value parsers of flags used by more than one command (docs/cli.md).

use std::fs::File;
use std::io::Write;
use std::sync::{Mutex, OnceLock};

/// `relax`'s exit statuses: the one list (`relax --help` prints [`HELP`], docs/cli.md repeats
/// it, tests/cli_doc.rs checks both).
pub mod exit {
    /// Done: the mission reached its target, the survey was flown, the command did its work.
    pub const OK: u8 = 0;
    /// A runtime error: a file did not read, a process did not start, a plan was not found.
    pub const RUNTIME_ERROR: u8 = 1;
    /// A usage error: a bad flag, value or combination of flags (clap's own status).
    pub const USAGE: u8 = 2;
    /// `relax sim`: the vehicle touched an obstacle.
    pub const COLLIDED: u8 = 3;
    /// `relax sim`: neither reached nor down within the time limit.
    pub const TIMEOUT: u8 = 4;
    /// `relax sim`: touched down outside the reach radius of the target.
    pub const MISSED: u8 = 5;
    /// `relax sim --survey`: the pilot did not fly the circuit to its end.
    pub const NOT_FLOWN: u8 = 6;
    /// `relax replay`: this build decides otherwise than the recording.
    pub const DIFFERENT: u8 = 7;
    /// Every status, in order.
    #[cfg(test)]
    pub const ALL: [u8; 8] = [
        OK,
        RUNTIME_ERROR,
        USAGE,
        COLLIDED,
        TIMEOUT,
        MISSED,
        NOT_FLOWN,
        DIFFERENT,
    ];
    /// The statuses as `relax --help` lists them: each item opens with its number.
    pub const HELP: &str = "Exit status: 0 done (reached or flown), 1 runtime error, 2 usage error, \
        3 collided, 4 timeout, 5 missed the target, 6 survey not flown to its end, 7 replay \
        differs from the recording.";
}

/// A usage error (exit status 2) that clap could not see: a combination of flags or a value
/// judged after parsing. The message names the flags.
pub fn usage(msg: impl std::fmt::Display) -> anyhow::Error {
    clap::Error::raw(clap::error::ErrorKind::ArgumentConflict, format!("{msg}\n")).into()
}

/// The exit status of a command's error, printing it: usage errors as clap prints its own.
pub fn report_error(e: &anyhow::Error) -> u8 {
    match e.downcast_ref::<clap::Error>() {
        Some(ce) => {
            let _ = ce.print();
            exit::USAGE
        }
        None => {
            eprintln!("relax: {e:#}");
            exit::RUNTIME_ERROR
        }
    }
}

/// The original stdout while `--json` holds it for the JSON document.
static JSON_SINK: OnceLock<Mutex<File>> = OnceLock::new();

/// `--json`: from here on stdout carries only what [`emit_json`] writes. File descriptor 1 is
/// pointed at stderr, so every other line (the commands', the library's, a child's that
/// inherits it) lands there; the document goes to a copy of the original stdout.
pub fn divert_stdout_for_json() -> anyhow::Result<()> {
    use std::os::fd::AsFd;
    std::io::stdout().flush()?;
    let saved = nix::unistd::dup(std::io::stdout().as_fd())?;
    nix::unistd::dup2_stdout(std::io::stderr().as_fd())?;
    let _ = JSON_SINK.set(Mutex::new(File::from(saved)));
    Ok(())
}

/// Writes one JSON document on one line to stdout (the original one under `--json`).
pub fn emit_json(v: &impl serde::Serialize) -> anyhow::Result<()> {
    let line = serde_json::to_string(v)?;
    match JSON_SINK.get() {
        Some(sink) => {
            let mut f = sink
                .lock()
                .map_err(|_| anyhow::anyhow!("stdout lock poisoned"))?;
            writeln!(f, "{line}")?;
            f.flush()?;
        }
        None => {
            let mut out = std::io::stdout().lock();
            writeln!(out, "{line}")?;
            out.flush()?;
        }
    }
    Ok(())
}

/// `--scenario`: a built-in name or a scenario TOML (a path ending in `.toml` or an existing
/// file); anything else is refused at once, naming the built-in ones.
pub fn scenario_arg(s: &str) -> Result<String, String> {
    let names = relax::sim::scenario::Scenario::builtin_names();
    if names.contains(&s) || s.ends_with(".toml") || std::path::Path::new(s).exists() {
        Ok(s.to_string())
    } else {
        Err(format!(
            "not a built-in scenario ({}) nor a scenario file",
            names.join(", ")
        ))
    }
}

/// A number of seconds (or metres) that may not be negative: `>= 0` and finite.
pub fn non_negative(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        Ok(v) => Err(format!("must be a finite number >= 0, got {v}")),
        Err(e) => Err(format!("not a number: {e}")),
    }
}

/// A number of seconds (or metres) that must be positive: `> 0` and finite.
pub fn positive(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        Ok(v) => Err(format!("must be a finite number > 0, got {v}")),
        Err(e) => Err(format!("not a number: {e}")),
    }
}

/// A `u64` written in decimal or as `0x` hex (underscores allowed), for clap.
pub fn parse_u64_hex(text: &str) -> std::result::Result<u64, String> {
    let t = text.trim().replace('_', "");
    let parsed = match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(hex) => u64::from_str_radix(hex, 16),
        None => t.parse(),
    };
    parsed.map_err(|e| format!("`{text}` is not a decimal or 0x-hex u64: {e}"))
}

/// `relax plan --planner`: the names relaxd's `planning.planner` takes, with the spellings the
/// planner factory also accepts kept as hidden aliases.
pub fn planner_values() -> Vec<clap::builder::PossibleValue> {
    use clap::builder::PossibleValue;
    relax::planning::api::PLANNER_NAMES
        .iter()
        .map(|&name| {
            let v = PossibleValue::new(name);
            match name {
                "rrt-connect" => v.alias("rrtconnect"),
                "rrt-star" => v.alias("rrtstar"),
                "astar" => v.alias("a-star"),
                "theta-star" => v.alias("thetastar"),
                _ => v,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_help_lists_every_exit_status_in_order() {
        let listed: Vec<u8> = exit::HELP
            .trim_start_matches("Exit status:")
            .split(',')
            .map(|item| {
                let n = item.split_whitespace().next().expect("a number");
                n.parse()
                    .unwrap_or_else(|_| panic!("{item:?} opens with no number"))
            })
            .collect();
        assert_eq!(listed, exit::ALL);
    }

    #[test]
    fn every_planner_alias_builds_a_planner() {
        let opts = relax::planning::PlanOptions::default();
        for v in planner_values() {
            for name in v.get_name_and_aliases() {
                relax::planning::api::make_planner(name, &opts)
                    .unwrap_or_else(|e| panic!("{name}: {e}"));
            }
        }
    }

    #[test]
    fn a_scenario_is_a_built_in_name_or_a_file() {
        assert!(scenario_arg("farm").is_ok());
        assert!(scenario_arg("mine.toml").is_ok());
        let e = scenario_arg("moon").unwrap_err();
        assert!(e.contains("farm") && e.contains("arena"), "{e}");
    }
}
