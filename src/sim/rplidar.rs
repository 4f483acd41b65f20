//! rplidar (being written).
