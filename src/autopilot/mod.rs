//! autopilot (being written).
