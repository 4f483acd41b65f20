//! world (being written).
