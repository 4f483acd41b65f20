//! Simulator scenario files: no input panics, every error names the file, and a scenario that
//! loads gives a world (what `relax sim` builds from it next).
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::sim::scenario::Scenario;

const FILE: &str = "fuzz/scenario.toml";

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match Scenario::parse(text, FILE) {
        Ok(s) => {
            let _ = s.survey_world();
            let _ = s.world(1);
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with(FILE), "error does not name the file: {msg}");
        }
    }
});
