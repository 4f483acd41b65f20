//! The 2D pose algebra the mapper, the pose graph and the matchers share: composition, inverse
//! and the angle wrap, in the map frame's conventions (`crate::frames`).

use crate::msg::Pose2;

/// Wraps an angle into (-pi, pi] (the frames' convention, [`crate::frames::wrap_pi`]).
pub use crate::frames::wrap_pi as wrap;

/// Composes `a` then `b` (b expressed in a's frame).
pub fn compose(a: Pose2, b: Pose2) -> Pose2 {
    let (s, c) = a.yaw.sin_cos();
    Pose2 {
        x: a.x + c * b.x - s * b.y,
        y: a.y + s * b.x + c * b.y,
        yaw: wrap(a.yaw + b.yaw),
    }
}

/// The inverse transform of `p`.
pub fn inverse(p: Pose2) -> Pose2 {
    let (s, c) = p.yaw.sin_cos();
    Pose2 {
        x: -(c * p.x + s * p.y),
        y: -(-s * p.x + c * p.y),
        yaw: wrap(-p.yaw),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_composed_with_its_inverse_is_the_identity() {
        let p = Pose2 {
            x: 1.5,
            y: -2.0,
            yaw: 3.0,
        };
        let id = compose(p, inverse(p));
        assert!(
            id.x.abs() < 1e-12 && id.y.abs() < 1e-12 && id.yaw.abs() < 1e-12,
            "{id:?}"
        );
        assert_eq!(wrap(std::f64::consts::PI), std::f64::consts::PI);
        assert!((wrap(-std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-15);
    }
}
