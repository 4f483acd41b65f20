//! The map -> world "point transformer". The paper rotates the map by a weighted angle from three
//! map edges and scales each axis by the ratio of the world extents (xMinG..xMaxG, yMinG..yMaxG) to
//! the map corner distances (Eq. 1-2). Its general least-squares form is a 2-D similarity
//! (rotation, uniform scale, translation) fitted to two or more point correspondences (Umeyama
//! 1991); the four map corners UL, UR, LR, LL and the world extents are one way to supply them.

use super::Point;

/// Why a similarity cannot be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TransformError {
    /// Source and destination lists differ in length.
    #[error("{src} source points but {dst} destination points")]
    LengthMismatch {
        /// Source count.
        src: usize,
        /// Destination count.
        dst: usize,
    },
    /// Fewer than two correspondences.
    #[error("{0} correspondences; a similarity needs at least 2")]
    TooFew(usize),
    /// All source points coincide (or a coordinate is not finite).
    #[error("degenerate correspondences: the source points coincide or are not finite")]
    Degenerate,
}

/// `p' = scale * R(rotation) * p + translation`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Similarity2 {
    /// Uniform scale (> 0).
    pub scale: f64,
    /// Rotation, rad (CCW).
    pub rotation_rad: f64,
    /// Translation, world m.
    pub translation: [f64; 2],
}

impl Default for Similarity2 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Similarity2 {
    /// The identity (map frame = world frame).
    pub fn identity() -> Self {
        Similarity2 {
            scale: 1.0,
            rotation_rad: 0.0,
            translation: [0.0, 0.0],
        }
    }

    /// Applies the transform to `p`.
    pub fn apply(&self, p: Point) -> Point {
        let (s, c) = self.rotation_rad.sin_cos();
        [
            self.scale * (c * p[0] - s * p[1]) + self.translation[0],
            self.scale * (s * p[0] + c * p[1]) + self.translation[1],
        ]
    }

    /// Applies the transform to every point.
    pub fn apply_all(&self, ps: &[Point]) -> Vec<Point> {
        ps.iter().map(|&p| self.apply(p)).collect()
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Self {
        let inv = Similarity2 {
            scale: 1.0 / self.scale,
            rotation_rad: -self.rotation_rad,
            translation: [0.0, 0.0],
        };
        let t = inv.apply(self.translation);
        Similarity2 {
            translation: [-t[0], -t[1]],
            ..inv
        }
    }
}

/// A fitted similarity and its residuals.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SimilarityFit {
    /// The least-squares transform.
    pub transform: Similarity2,
    /// Root-mean-square residual |T(src) - dst|, destination units.
    pub rms: f64,
    /// Largest residual, destination units.
    pub max_residual: f64,
}

/// Least-squares similarity with `T(src[i]) ~ dst[i]` (Umeyama's closed form, no reflection).
pub fn fit_similarity(src: &[Point], dst: &[Point]) -> Result<SimilarityFit, TransformError> {
    if src.len() != dst.len() {
        return Err(TransformError::LengthMismatch {
            src: src.len(),
            dst: dst.len(),
        });
    }
    let n = src.len();
    if n < 2 {
        return Err(TransformError::TooFew(n));
    }
    let nf = n as f64;
    let mean = |ps: &[Point]| {
        let s = ps
            .iter()
            .fold([0.0, 0.0], |a, p| [a[0] + p[0], a[1] + p[1]]);
        [s[0] / nf, s[1] / nf]
    };
    let (ms, md) = (mean(src), mean(dst));
    let (mut dot, mut cross, mut var) = (0.0, 0.0, 0.0);
    for (s, d) in src.iter().zip(dst) {
        let x = [s[0] - ms[0], s[1] - ms[1]];
        let y = [d[0] - md[0], d[1] - md[1]];
        dot += x[0] * y[0] + x[1] * y[1];
        cross += x[0] * y[1] - x[1] * y[0];
        var += x[0] * x[0] + x[1] * x[1];
    }
    if !(var.is_finite() && var > 1e-300 && dot.is_finite() && cross.is_finite()) {
        return Err(TransformError::Degenerate);
    }
    let rotation_rad = cross.atan2(dot);
    let scale = dot.hypot(cross) / var;
    if scale <= 0.0 {
        return Err(TransformError::Degenerate);
    }
    let mut t = Similarity2 {
        scale,
        rotation_rad,
        translation: [0.0, 0.0],
    };
    let m = t.apply(ms);
    t.translation = [md[0] - m[0], md[1] - m[1]];
    let (mut ss, mut mx) = (0.0f64, 0.0f64);
    for (s, d) in src.iter().zip(dst) {
        let p = t.apply(*s);
        let r = (p[0] - d[0]).hypot(p[1] - d[1]);
        ss += r * r;
        mx = mx.max(r);
    }
    Ok(SimilarityFit {
        transform: t,
        rms: (ss / nf).sqrt(),
        max_residual: mx,
    })
}

/// The paper's correspondences: map corners `[UL, UR, LR, LL]` (map m) to the world rectangle
/// `x_min..x_max, y_min..y_max` (UL -> (x_min, y_max), UR -> (x_max, y_max), LR -> (x_max, y_min),
/// LL -> (x_min, y_min)).
pub fn fit_corners(
    map_corners: [Point; 4],
    x_min: f64,
    x_max: f64,
    y_min: f64,
    y_max: f64,
) -> Result<SimilarityFit, TransformError> {
    let world = [
        [x_min, y_max],
        [x_max, y_max],
        [x_max, y_min],
        [x_min, y_min],
    ];
    fit_similarity(&map_corners, &world)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn recovers_a_known_transform_with_noise() {
        let truth = Similarity2 {
            scale: 1.7,
            rotation_rad: 0.6,
            translation: [12.0, -4.0],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let src: Vec<Point> = (0..40)
            .map(|_| [rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0)])
            .collect();
        let sigma = 0.02;
        let dst: Vec<Point> = src
            .iter()
            .map(|&p| {
                let q = truth.apply(p);
                [
                    q[0] + rng.random_range(-sigma..sigma),
                    q[1] + rng.random_range(-sigma..sigma),
                ]
            })
            .collect();
        let fit = fit_similarity(&src, &dst).unwrap();
        assert!((fit.transform.scale - 1.7).abs() < 1e-3);
        assert!((fit.transform.rotation_rad - 0.6).abs() < 1e-3);
        assert!((fit.transform.translation[0] - 12.0).abs() < 0.02);
        assert!((fit.transform.translation[1] + 4.0).abs() < 0.02);
        assert!(fit.rms > 0.0 && fit.rms < sigma * 1.5, "{}", fit.rms);
    }

    #[test]
    fn exact_with_two_points_and_inverse() {
        let src = [[0.0, 0.0], [1.0, 0.0]];
        let dst = [[5.0, 5.0], [5.0, 7.0]];
        let fit = fit_similarity(&src, &dst).unwrap();
        assert!(fit.rms < 1e-12);
        assert!((fit.transform.scale - 2.0).abs() < 1e-12);
        assert!((fit.transform.rotation_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        let back = fit.transform.inverse().apply([5.0, 7.0]);
        assert!((back[0] - 1.0).abs() < 1e-12 && back[1].abs() < 1e-12);
        assert_eq!(Similarity2::identity().apply([3.0, 4.0]), [3.0, 4.0]);
    }

    #[test]
    fn corners_and_errors() {
        // A 100 x 50 px map at 0.1 m whose world is 20 x 10 m: scale 2, offset (-10, -5).
        let corners = [[0.0, 5.0], [10.0, 5.0], [10.0, 0.0], [0.0, 0.0]];
        let fit = fit_corners(corners, -10.0, 10.0, -5.0, 5.0).unwrap();
        assert!((fit.transform.scale - 2.0).abs() < 1e-12);
        let p = fit.transform.apply([5.0, 2.5]);
        assert!(p[0].abs() < 1e-9 && p[1].abs() < 1e-9);
        assert_eq!(
            fit_similarity(&[[0.0, 0.0]], &[[1.0, 1.0]]),
            Err(TransformError::TooFew(1))
        );
        assert!(matches!(
            fit_similarity(&[[1.0, 1.0], [1.0, 1.0]], &[[0.0, 0.0], [1.0, 0.0]]),
            Err(TransformError::Degenerate)
        ));
        assert!(matches!(
            fit_similarity(&[[1.0, 1.0]], &[]),
            Err(TransformError::LengthMismatch { .. })
        ));
    }
}
