//! The re-planner's state (Eq. 3-5): `[x_d, y_d, z_d, d_0, ..., d_7]`.

use crate::perception::SECTORS;
use serde::{Deserialize, Serialize};

/// Number of values in an observation (paper Table III: state size 11).
pub const OBS_LEN: usize = 3 + SECTORS;

/// One observation, in the paper's order.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Target minus current position, map frame ENU, metres: `[x_d, y_d, z_d]`.
    pub direction: [f32; 3],
    /// Sector distances `d_0..d_7` after the noise filter, metres, in `[0, det_range]`; sector `i`
    /// is action `i`'s direction ([`crate::perception::sectors`]).
    pub sectors: [f32; SECTORS],
}

impl Observation {
    /// As the network's input, `[x_d, y_d, z_d, d_0..d_7]`.
    pub fn to_array(&self) -> [f32; OBS_LEN] {
        let mut a = [0.0; OBS_LEN];
        a[..3].copy_from_slice(&self.direction);
        a[3..].copy_from_slice(&self.sectors);
        a
    }

    /// As [`Observation::to_array`], in a `Vec`.
    pub fn to_vec(&self) -> Vec<f32> {
        self.to_array().to_vec()
    }

    /// Inverse of [`Observation::to_array`].
    pub fn from_array(a: [f32; OBS_LEN]) -> Self {
        let mut direction = [0.0; 3];
        let mut sectors = [0.0; SECTORS];
        direction.copy_from_slice(&a[..3]);
        sectors.copy_from_slice(&a[3..]);
        Observation { direction, sectors }
    }

    /// Horizontal distance to the target, metres.
    pub fn horizontal_distance(&self) -> f32 {
        self.direction[0].hypot(self.direction[1])
    }

    /// Map-frame bearing of the target, radians CCW from east (0 when at the target).
    pub fn target_bearing(&self) -> f64 {
        (self.direction[1] as f64).atan2(self.direction[0] as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_layout_is_the_papers_order_and_round_trips() {
        // GIVEN an observation with distinct values
        let o = Observation {
            direction: [1.0, -2.0, 0.5],
            sectors: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8],
        };
        // WHEN flattened THEN direction comes first, then d_0..d_7
        let a = o.to_array();
        assert_eq!(a, [1.0, -2.0, 0.5, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]);
        assert_eq!(o.to_vec(), a.to_vec());
        // AND it round-trips
        assert_eq!(Observation::from_array(a), o);
        assert!((o.horizontal_distance() - 5f32.sqrt()).abs() < 1e-6);
        assert!((o.target_bearing() - (-2f64).atan2(1.0)).abs() < 1e-12);
    }
}
