//! vehicle (being written).
