//! A map's PGM image (P5 or P2) under each pixel interpretation: no input panics, every error
//! names the image file, and a decoded map has one cell per pixel.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::mapping::map_file::{map_from_pgm, parse_meta};
use std::path::Path;

const PGM: &str = "fuzz/map.pgm";

fuzz_target!(|data: &[u8]| {
    let Some((&which, image)) = data.split_first() else {
        return;
    };
    let mode = ["trinary", "scale", "raw"][which as usize % 3];
    let negate = (which >> 2) & 1;
    let yaml = format!(
        "image: map.pgm\nresolution: 0.05\norigin: [-1.0, -2.0, 0.0]\nnegate: {negate}\nmode: {mode}\n"
    );
    let (meta, _) = parse_meta(Path::new("fuzz/map.yaml"), &yaml).expect("valid YAML");
    match map_from_pgm(&meta, Path::new(PGM), image) {
        Ok(map) => {
            assert_eq!(map.cells.len(), map.width as usize * map.height as usize);
            assert!(map.width > 0 && map.height > 0);
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with(PGM), "error does not name the file: {msg}");
        }
    }
});
