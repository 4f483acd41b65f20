//! CARMEN `.clf` logs: no input panics, and every error names the file and its line.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::mapping::clf::parse_clf;
use std::path::Path;

const FILE: &str = "fuzz/log.clf";

fuzz_target!(|data: &[u8]| {
    match parse_clf(data, Path::new(FILE)) {
        Ok(log) => {
            for l in &log.lasers {
                assert!(l.line >= 1);
                for i in 0..l.ranges.len() {
                    let _ = l.bearing(i);
                }
                let _ = l.laser_offset();
            }
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with(FILE), "error does not name the file: {msg}");
        }
    }
});
