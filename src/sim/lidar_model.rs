//! lidar_model (being written).
