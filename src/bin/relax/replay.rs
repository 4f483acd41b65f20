//! `relax replay`: a flight recording's inputs through today's flight core, its decisions
//! compared with the recorded ones (`relax::recorder::replay`).

use anyhow::Result;
use relax::recorder::reader::read;
use relax::recorder::replay::{ReplayReport, replay as replay_recording};
use std::path::PathBuf;
use std::process::ExitCode;

/// `relax replay`'s arguments.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// The recording: its first file (`flight-NNNNNN.mcap`); its further parts beside it
    /// (`flight-NNNNNN-2.mcap`, ...) are read too.
    file: PathBuf,
}

use super::exit::DIFFERENT;

fn json(report: &ReplayReport) -> serde_json::Value {
    serde_json::json!({
        "identical": report.identical(),
        "inputs": report.inputs,
        "scans": report.scans,
        "duration_s": report.duration_s,
        "input_mismatches": report.input_mismatches,
        "warnings": report.warnings,
        "channels": report.channels.iter().map(|c| serde_json::json!({
            "topic": c.topic, "recorded": c.recorded, "replayed": c.replayed, "differing": c.differing,
        })).collect::<Vec<_>>(),
    })
}

/// `relax replay`.
pub fn replay(args: ReplayArgs, json_out: bool) -> Result<ExitCode> {
    let rec = read(&args.file)?;
    let report = replay_recording(&rec)
        .map_err(|e| anyhow::anyhow!("{}: cannot replay: {e}", args.file.display()))?;
    let s = &rec.setup;
    println!(
        "replay {} ({} file{}; recorded by {}, policy {}): {:.1} s, {} inputs, {} scans",
        args.file.display(),
        rec.files.len(),
        if rec.files.len() == 1 { "" } else { "s" },
        s.source,
        s.policy,
        report.duration_s,
        report.inputs,
        report.scans
    );
    for w in &report.warnings {
        println!("warning: {w}");
    }
    println!("| channel | recorded | replayed | differing |");
    println!("|---|---|---|---|");
    for c in &report.channels {
        println!(
            "| {} | {} | {} | {} |",
            c.topic, c.recorded, c.replayed, c.differing
        );
    }
    for m in report.input_mismatches.iter().take(5) {
        println!("input not fed as recorded: {m}");
    }
    let first = report
        .channels
        .iter()
        .filter_map(|c| c.first.first())
        .min_by_key(|d| {
            d.recorded
                .as_ref()
                .or(d.replayed.as_ref())
                .map_or(u64::MAX, |m| m.0)
        });
    if let Some(d) = first {
        let at = d
            .recorded
            .as_ref()
            .or(d.replayed.as_ref())
            .map_or(0, |m| m.0);
        println!(
            "first difference: {:.3} s on {} (message {}):",
            at as f64 * 1e-9,
            d.topic,
            d.index
        );
        let show = |m: &Option<(u64, String)>| {
            m.as_ref().map_or("(none)".to_string(), |(t, j)| {
                format!("{:.3} s {}", *t as f64 * 1e-9, truncate(j, 300))
            })
        };
        println!("  recorded: {}", show(&d.recorded));
        println!("  replayed: {}", show(&d.replayed));
    }
    if report.identical() {
        println!(
            "identical: every phase, decision, setpoint, status line and MAVLink frame as recorded"
        );
    } else {
        println!("DIFFERENT: this build and configuration decide otherwise than the recording");
    }
    if json_out {
        super::emit_json(&json(&report))?;
    }
    Ok(if report.identical() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(DIFFERENT)
    })
}

fn truncate(s: &str, n: usize) -> String {
    if s.len() <= n {
        return s.to_string();
    }
    let mut end = n;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}...", &s[..end])
}
