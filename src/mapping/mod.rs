//! Occupancy mapping: map files (ROS `map_server` PGM + YAML) now; the log-odds grid, the
//! multi-resolution map, the Hector-style scan matcher and the mapper follow.
//!
//! Everything here is pure synchronous Rust except [`map_file`], whose job is file I/O.

pub mod map_file;

pub use map_file::{Cell, MapFileError, MapImage, load_map, save_map};
