//! A map's YAML file (with a small valid image): no input panics, and every error names the
//! YAML file.
#![no_main]

use libfuzzer_sys::fuzz_target;
use relax::mapping::map_file::{map_from_pgm, parse_meta};
use std::path::Path;

const YAML: &str = "fuzz/map.yaml";
/// 3 x 2 pixels: free, unknown, occupied on top; occupied, free, unknown below.
const PGM: &[u8] = b"P5\n3 2\n255\n\xfe\xcd\x00\x00\xfe\xcd";

fuzz_target!(|data: &[u8]| {
    // Files are read as UTF-8; anything else is an I/O error before the parser runs.
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match parse_meta(Path::new(YAML), text) {
        Ok((meta, line)) => {
            assert!(
                line >= 1 && line <= text.lines().count(),
                "image line {line}"
            );
            let map = map_from_pgm(&meta, Path::new("fuzz/map.pgm"), PGM).expect("valid image");
            assert_eq!(map.cells.len(), 6);
            // The cell of every corner, as the planner and the localizer ask.
            let (x0, y0) = (map.origin[0], map.origin[1]);
            for (ix, iy) in [(0, 0), (2, 1), (3, 2), (-1, -1)] {
                let (x, y) = map.cell_center(ix, iy);
                let _ = map.world_to_cell(x, y);
                let _ = map.world_to_cell_unbounded(x - x0, y - y0);
            }
        }
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.starts_with(YAML), "error does not name the file: {msg}");
        }
    }
});
