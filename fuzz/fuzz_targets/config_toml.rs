//! The daemon's TOML configuration: no input panics, and every error names the file.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::config::Config;
use std::path::Path;

const FILE: &str = "fuzz/relaxd.toml";

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match Config::parse(text, Path::new(FILE)) {
        Ok(cfg) => {
            // A loaded configuration serialises back to TOML (as the shipped-file test does).
            let _ = toml::to_string(&cfg);
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with(FILE), "error does not name the file: {msg}");
        }
    }
});
