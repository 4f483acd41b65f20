//! px4 (being written).
