//! navigator (being written).
