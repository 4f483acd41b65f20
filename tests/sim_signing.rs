//! MAVLink 2 signing on the autopilot link, flown in lockstep against the PX4 stand-in: relaxd's
//! core signs everything, installs its key with SETUP_SIGNING, the stand-in then signs what it
//! sends and refuses what is not signed, and a ground station's MISSION_START is obeyed only
//! when it is signed.

use mavlink::MavHeader;
use mavlink::dialects::common::*;
use relax::autopilot::signing::{Signer, SigningEpoch, SigningKey};
use relax::autopilot::wire::{encode, encode_signed};
use relax::config::Config;
use relax::flight::Flight;
use relax::mission::StartMode;
use relax::sim::lockstep::{LOCKSTEP_SIGNING_KEY, LockstepOptions, LockstepRun, run_mission};
use relax::sim::report::SimOutcome;
use relax::sim::scenario::Scenario;
use relax::time::Timestamp;

fn signed_config(allow_unsigned: bool) -> Config {
    let mut cfg = Config::default();
    cfg.autopilot.signing.enabled = true;
    cfg.autopilot.signing.allow_unsigned_from_autopilot = allow_unsigned;
    cfg
}

fn fly(cfg: Config, opts: &LockstepOptions) -> LockstepRun {
    let sc = Scenario::builtin("empty").unwrap();
    let policy = Flight::policy_from_config(&cfg).expect("the baseline policy always loads");
    run_mission(sc, 1, cfg, policy, None, opts)
}

fn notes(run: &LockstepRun) -> String {
    run.notes
        .iter()
        .map(|(t, n)| format!("{t:.1}s {n}"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// MISSION_START from a ground station (255/190) to relaxd (1/191), framed at `t_s`: signed
/// with `key` on link 1, or unsigned.
fn mission_start(t_s: f64, key: Option<&SigningKey>) -> (f64, Vec<u8>) {
    let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_MISSION_START,
        target_system: 1,
        target_component: 191,
        ..COMMAND_LONG_DATA::default()
    });
    let h = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    let mut out = Vec::new();
    match key {
        Some(k) => {
            let mut s = Signer::new(k.clone(), 1, SigningEpoch::LOCKSTEP);
            encode_signed(h, &msg, &mut s, Timestamp::from_secs_f64(t_s), &mut out);
        }
        None => encode(h, &msg, &mut out),
    }
    (t_s, out)
}

#[test]
fn a_signed_link_flies_the_mission_with_every_frame_signed_both_ways() {
    // Telemetry must be signed too: the stand-in signs once it has the key.
    let run = fly(signed_config(false), &LockstepOptions::default());
    let text = notes(&run);
    assert_eq!(run.report.outcome, SimOutcome::Reached, "{text}");
    assert!(run.report.collisions.is_empty());
    // Once at the stand-in's first, unsigned heartbeat (refused: it could not be heard before
    // it had the key), once on connection.
    assert_eq!(run.companion_sent["SETUP_SIGNING"].count, 2, "{text}");
    assert_eq!(
        run.px4_signing_refused,
        Some(0),
        "the stand-in refused relaxd's frames"
    );
    let s = run.signing.expect("signing on");
    // Only what the stand-in sent in the first few milliseconds, before the key arrived, came
    // unsigned (9 frames), and was refused; everything after was signed and valid.
    assert!(s.refused_other <= 20, "{s:?}\n{text}");
    assert_eq!(s.refused_commands, 0, "{s:?}");
    assert_eq!(s.unsigned_accepted, 0, "{s:?}");
    assert!(s.valid > 1000, "{s:?}");
    assert!(
        run.px4_signed_frames >= s.valid,
        "{} {s:?}",
        run.px4_signed_frames
    );
}

#[test]
fn unsigned_mission_start_is_ignored_and_a_signed_one_obeyed() {
    let opts = LockstepOptions {
        start: StartMode::Command,
        gcs_frames: vec![
            mission_start(15.0, None),
            mission_start(16.0, Some(&SigningKey::from_bytes([7; 32]))),
            mission_start(20.0, Some(&LOCKSTEP_SIGNING_KEY)),
        ],
        ..LockstepOptions::default()
    };
    let run = fly(signed_config(true), &opts);
    let text = notes(&run);
    assert_eq!(run.report.outcome, SimOutcome::Reached, "{text}");
    // One answer only: ACCEPTED to the signed command; the others got none.
    assert_eq!(run.companion_sent["COMMAND_ACK"].count, 1, "{text}");
    let accepted: Vec<_> = run
        .notes
        .iter()
        .filter(|(_, n)| n.contains("start command accepted"))
        .collect();
    assert_eq!(accepted.len(), 1, "{text}");
    assert!(accepted[0].0 >= 20.0, "{text}");
    for why in ["unsigned", "bad signature"] {
        assert!(
            text.contains(&format!(
                "ignored COMMAND_LONG from system 255 component 190: {why}"
            )),
            "no {why} warning:\n{text}"
        );
    }
    let s = run.signing.expect("signing on");
    assert_eq!(s.refused_commands, 2, "{s:?}");
}

#[test]
fn without_signing_nothing_is_signed() {
    let run = fly(Config::default(), &LockstepOptions::default());
    assert_eq!(run.report.outcome, SimOutcome::Reached, "{}", notes(&run));
    assert!(!run.companion_sent.contains_key("SETUP_SIGNING"));
    assert_eq!(run.signing, None);
    assert_eq!(run.px4_signing_refused, None);
    assert_eq!(run.px4_signed_frames, 0);
}
