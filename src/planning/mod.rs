//! planning (being written).
