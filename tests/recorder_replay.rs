//! The flight recorder end to end: a lockstep flight recorded into an MCAP file, read back and
//! flown again through the core (`relax replay`), with no difference; rotation into parts; a
//! changed decision found; and bad files refused with an error that names the file.
//!
//! The golden replay records and replays in the same test rather than replaying a committed
//! recording to zero differences: a committed flight stops replaying identically whenever the
//! code legitimately decides otherwise (a tuned navigator, a new status line), and would have to
//! be re-recorded with every such change. Today's build against today's recording is what
//! `relax replay` promises. The committed recording (tests/data/) checks the other promise:
//! that a file written by an earlier build still reads and replays.

use relax::config::Config;
use relax::flight::Flight;
use relax::recorder::config::MavlinkFrames;
use relax::recorder::reader::read;
use relax::recorder::replay::replay;
use relax::recorder::{RecorderOptions, SinkMode, Target};
use relax::route::RoutePlanner;
use relax::sim::lockstep::{LockstepOptions, LockstepRun, run_mission};
use relax::sim::scenario::Scenario;
use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// A fresh folder of the test's own, removed when the test passes.
struct Temp(PathBuf);

impl Temp {
    fn new(test: &str) -> Temp {
        let dir = std::env::temp_dir().join(format!("relax-{test}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Temp(dir)
    }

    fn file(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Temp {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

fn record_to(path: &Path) -> RecorderOptions {
    RecorderOptions {
        target: Target::File(path.to_path_buf()),
        max_file_bytes: 64_000_000,
        budget_bytes: 1_000_000_000,
        flush: Duration::from_secs(1),
        mode: SinkMode::Lossless,
        mavlink_in: MavlinkFrames::Read,
    }
}

fn fly(sc: &Scenario, seed: u64, opts: &LockstepOptions) -> LockstepRun {
    let cfg = Config::default();
    let policy = Flight::policy_from_config(&cfg).unwrap();
    let image = relax::sim::survey::survey_map(sc, 0.1);
    let mut planning = cfg.planning.clone();
    planning.map_origin_in_local_m = [-sc.start.x, -sc.start.y];
    let planner = RoutePlanner::from_image(&image, &planning, Path::new("survey")).unwrap();
    run_mission(sc.clone(), seed, cfg, policy, Some(planner), opts)
}

fn assert_identical(path: &Path) {
    let rec = read(path).unwrap_or_else(|e| panic!("{e}"));
    let report = replay(&rec).unwrap_or_else(|e| panic!("{e}"));
    assert!(report.scans > 100, "{report:?}");
    for c in &report.channels {
        assert!(c.recorded > 0 || c.topic == "/relax/q_values", "{c:?}");
    }
    assert!(report.identical(), "{report:#?}");
}

#[test]
fn a_lockstep_flight_replays_with_no_difference_and_the_recorder_only_observes() {
    let sc = Scenario::builtin("empty").unwrap();
    let tmp = Temp::new("recorder-observes");
    let path = tmp.file("empty-seed1.mcap");
    let plain = fly(&sc, 1, &LockstepOptions::default());
    let opts = LockstepOptions {
        record: Some(record_to(&path)),
        ..Default::default()
    };
    let recorded = fly(&sc, 1, &opts);
    let summary = recorded.recording.clone().unwrap().unwrap();
    assert_eq!(summary.files, vec![path.clone()]);
    assert_eq!(summary.dropped, 0);
    assert_eq!(
        format!("{:?}", plain.report),
        format!("{:?}", recorded.report)
    );
    assert_eq!(plain.track, recorded.track);
    assert_eq!(plain.notes, recorded.notes);
    eprintln!(
        "{} bytes, {} records, {:.1} s",
        summary.bytes, summary.records, recorded.report.time_s
    );
    assert_identical(&path);
}

/// The farm, with re-plans off the decision loop as relaxd runs them (their results handed in
/// 0.3 s later) and files of at most 300 kB: several parts, replayed as one flight.
#[test]
fn a_flight_in_parts_with_background_replans_replays_with_no_difference() {
    let sc = Scenario::builtin("farm").unwrap();
    let tmp = Temp::new("recorder-parts");
    let path = tmp.file("farm-seed1.mcap");
    let opts = LockstepOptions {
        record: Some(RecorderOptions {
            max_file_bytes: 300_000,
            ..record_to(&path)
        }),
        replan_latency: Some(Duration::from_millis(300)),
        ..Default::default()
    };
    let run = fly(&sc, 1, &opts);
    let summary = run.recording.clone().unwrap().unwrap();
    assert!(summary.files.len() >= 3, "{summary:?}");
    assert_eq!(summary.files[1], tmp.file("farm-seed1-2.mcap"));
    assert!(
        run.notes.iter().any(|(_, n)| n.contains("re-planned")),
        "{:?}",
        run.notes
    );
    let rec = read(&path).unwrap();
    assert_eq!(rec.files, summary.files);
    assert!(rec.setup.background_replans);
    assert_identical(&path);
    // A later part alone is refused, naming the flight.
    let err = read(&summary.files[1]).unwrap_err().to_string();
    assert!(
        err.contains("farm-seed1-2.mcap") && err.contains("part 2"),
        "{err}"
    );
}

/// A copy of the recording `from` with the messages on `topic` passed through `edit`.
fn rewrite(from: &Path, to: &Path, topic: &str, edit: impl Fn(usize, &[u8]) -> Vec<u8>) {
    let bytes = std::fs::read(from).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let file = std::io::BufWriter::new(std::fs::File::create(to).unwrap());
    let mut w = mcap::Writer::new(file).unwrap();
    let mut n = 0;
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let data = if m.channel.topic == topic {
            n += 1;
            Cow::Owned(edit(n - 1, &m.data))
        } else {
            m.data
        };
        w.write(&mcap::Message { data, ..m }).unwrap();
    }
    for i in &summary.metadata_indexes {
        w.write_metadata(&mcap::read::metadata(&bytes, i).unwrap())
            .unwrap();
    }
    for i in &summary.attachment_indexes {
        w.attach(&mcap::read::attachment(&bytes, i).unwrap())
            .unwrap();
    }
    w.finish().unwrap();
}

fn relax(args: &[&str]) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_relax"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn relax_replay_says_identical_finds_a_changed_decision_and_refuses_bad_files() {
    let sc = Scenario::builtin("empty").unwrap();
    let tmp = Temp::new("recorder-cli");
    let good = tmp.file("cli-good.mcap");
    let opts = LockstepOptions {
        record: Some(record_to(&good)),
        ..Default::default()
    };
    fly(&sc, 2, &opts).recording.unwrap().unwrap();
    let g = good.to_str().unwrap();
    let (code, out, _) = relax(&["replay", g]);
    assert_eq!(code, Some(0), "{out}");
    assert!(out.contains("identical"), "{out}");

    // One recorded action changed: replay finds it, there and only there.
    let changed = tmp.file("cli-changed.mcap");
    rewrite(&good, &changed, "/relax/action", |i, data| {
        let mut v: serde_json::Value = serde_json::from_slice(data).unwrap();
        if i == 5 {
            v["flown"] = serde_json::json!((v["flown"].as_u64().unwrap() + 1) % 8);
        }
        serde_json::to_vec(&v).unwrap()
    });
    let report = replay(&read(&changed).unwrap()).unwrap();
    let action = report
        .channels
        .iter()
        .find(|c| c.topic == "/relax/action")
        .unwrap();
    assert_eq!(
        (action.differing, action.first[0].index),
        (1, 5),
        "{report:#?}"
    );
    // With --json the report is stdout's one JSON document, the text on stderr.
    let (code, json, text) = relax(&["replay", changed.to_str().unwrap(), "--json"]);
    assert_eq!(code, Some(7), "{json}{text}");
    assert!(
        text.contains("first difference") && text.contains("/relax/action"),
        "{text}"
    );
    assert!(
        serde_json::from_str::<serde_json::Value>(json.trim()).is_ok(),
        "{json}"
    );

    // Bad files: exit 2, the file named and what is wrong with it, never a panic.
    let text = tmp.file("not-mcap.mcap");
    std::fs::write(&text, "not a recording\n").unwrap();
    let cut = tmp.file("cut.mcap");
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let foreign = tmp.file("foreign.mcap");
    {
        let file = std::io::BufWriter::new(std::fs::File::create(&foreign).unwrap());
        let mut w = mcap::Writer::new(file).unwrap();
        let mut meta = std::collections::BTreeMap::new();
        for (k, v) in [("format", "1"), ("part", "1")] {
            meta.insert(k.to_string(), v.to_string());
        }
        w.write_metadata(&mcap::records::Metadata {
            name: "relax".into(),
            metadata: meta,
        })
        .unwrap();
        let ch = w
            .add_channel(0, "/chatter", "json", &Default::default())
            .unwrap();
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ch,
                sequence: 0,
                log_time: 0,
                publish_time: 0,
            },
            b"{}",
        )
        .unwrap();
        w.finish().unwrap();
    }
    let missing = tmp.file("no-such-file.mcap");
    for (file, what) in [
        (&text, "not an MCAP file"),
        (&cut, "mcap recover"),
        (&foreign, "has no channel /relax/input"),
        (&missing, "cannot read"),
    ] {
        let f = file.to_str().unwrap();
        let (code, out, err) = relax(&["replay", f]);
        assert_eq!(code, Some(1), "{f}: {out}{err}");
        assert!(err.contains(f) && err.contains(what), "{f}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// The committed recording (a short lockstep flight: tests/data/README.md) still reads and
/// replays with this build: the file format stays readable. Whether its decisions still match
/// is printed, not asserted (see the module doc).
#[test]
fn the_committed_recording_still_reads_and_replays() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/empty-seed1-short.mcap");
    let rec = read(&path).unwrap_or_else(|e| panic!("{e}"));
    let report = replay(&rec).unwrap_or_else(|e| panic!("{e}"));
    assert!(report.scans > 10 && report.inputs > 1000, "{report:?}");
    eprintln!(
        "{}: {} inputs, {} scans; decisions as recorded: {}",
        path.display(),
        report.inputs,
        report.scans,
        report.identical()
    );
}

/// Writes tests/data/empty-seed1-short.mcap anew: `cargo test --release --test
/// recorder_replay -- --ignored`. The empty field with a stop (SIGTERM) 15 s in, 2 s into the cruise: relax lands there.
#[test]
#[ignore]
fn write_the_committed_recording() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/empty-seed1-short.mcap");
    let sc = Scenario::builtin("empty").unwrap();
    let opts = LockstepOptions {
        record: Some(record_to(&path)),
        faults: vec![relax::sim::lockstep::Fault::Shutdown {
            from_s: 15.0,
            until_s: 15.0,
        }],
        landing_grace: Duration::from_secs(5),
        ..Default::default()
    };
    let run = fly(&sc, 1, &opts);
    let s = run.recording.unwrap().unwrap();
    eprintln!(
        "{}: {} bytes, {} records",
        path.display(),
        s.bytes,
        s.records
    );
    assert!(s.bytes < 300_000, "{s:?}");
    let report = replay(&read(&path).unwrap()).unwrap();
    assert!(report.identical(), "{report:#?}");
}

/// Mapping mode (a pilot flies the arena's circuit; relaxd maps it as a passenger, its map
/// saves are inputs) and localization mode (GPS off, PX4 on relax's ODOMETRY: the localizer's
/// map rides in the recording) replay with no difference too.
#[test]
fn a_survey_and_a_gps_denied_flight_replay_with_no_difference() {
    let tmp = Temp::new("recorder-modes");
    let flights = [
        ("survey", relax::sim::survey::arena_survey()),
        (
            "gps-denied",
            relax::sim::survey::arena_localization(relax::sim::survey::gps_denied()),
        ),
    ];
    for (name, (sc, cfg, mut opts)) in flights {
        let path = tmp.file(&format!("{name}.mcap"));
        opts.record = Some(record_to(&path));
        let policy = Flight::policy_from_config(&cfg).unwrap();
        let run = run_mission(sc, 1, cfg, policy, None, &opts);
        run.recording.unwrap().unwrap();
        let rec = read(&path).unwrap_or_else(|e| panic!("{e}"));
        let report = replay(&rec).unwrap_or_else(|e| panic!("{e}"));
        assert!(report.identical(), "{name}: {report:#?}");
        assert!(report.scans > 100, "{name}: {report:?}");
        match name {
            "survey" => {
                assert!(rec.setup.config.mapping.enabled);
                let saves = rec
                    .messages
                    .iter()
                    .filter(|m| m.topic == "/relax/input")
                    .filter(|m| String::from_utf8_lossy(&m.data).contains("map_save"))
                    .count();
                assert!(saves > 0, "no map save recorded");
            }
            _ => {
                assert!(rec.setup.localization_map.is_some());
                let poses = rec
                    .messages
                    .iter()
                    .filter(|m| m.topic == "/localizer/pose")
                    .count();
                assert!(poses > 100, "{poses} localizer poses");
            }
        }
    }
}
