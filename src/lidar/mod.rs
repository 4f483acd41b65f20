//! lidar (being written).
