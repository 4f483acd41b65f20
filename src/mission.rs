//! mission (being written).
