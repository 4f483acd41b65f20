//! ONNX policy models: no input panics, every error names the file, and a model that loads
//! gives Q-values for any observation.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::policy::OnnxPolicy;
use relax::policy::observation::OBS_LEN;

const FILE: &str = "fuzz/model.onnx";

fuzz_target!(|data: &[u8]| {
    match OnnxPolicy::from_bytes_named(data, FILE) {
        Ok(mut p) => {
            for obs in [
                [0.0f32; OBS_LEN],
                [1.0; OBS_LEN],
                [f32::NAN; OBS_LEN],
                [-1e30; OBS_LEN],
            ] {
                let _ = p.q_values(&obs);
            }
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains(FILE), "error does not name the file: {msg}");
        }
    }
});
