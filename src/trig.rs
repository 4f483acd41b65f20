//! Single-precision sine, cosine and arc tangent for the per-return loops of perception.
//!
//! Levelling turns every lidar return into a horizontal bearing (a `sin_cos` and an `atan2`)
//! and the shield's corridor turns it back into a point (another `sin_cos`): three libm calls
//! per return were a fifth of an RL environment step, and the same share of relaxd's scan
//! handling on a Pi. These are Cephes' single-precision polynomials (Moshier, *Methods and
//! Programs for Mathematical Functions*), inlined, with the argument reduced in `f64`: within
//! 3e-7 rad or 2e-7 absolute of libm over the ranges the callers use (tested below), about
//! an `f32` ulp near π and far below the A1's 1/64° angle quantum.

use std::f32::consts::{FRAC_PI_2, FRAC_PI_4, PI};

/// `(sin a, cos a)` for `|a|` up to about 1e5 radians (bearings and their sums).
#[inline]
pub fn sin_cos_f32(a: f32) -> (f32, f32) {
    // Reduce to [-π/4, π/4] around the nearest multiple of π/2; f64 keeps the reduction exact
    // enough for any bearing.
    let q = f64::from(a) * std::f64::consts::FRAC_2_PI;
    // Rounding by truncation: `f64::round` is a libm call on baseline x86-64.
    let k = (if q >= 0.0 { q + 0.5 } else { q - 0.5 }) as i64 as f64;
    let r = (f64::from(a) - k * std::f64::consts::FRAC_PI_2) as f32;
    let z = r * r;
    let s = ((-1.951_529_6e-4 * z + 8.332_161e-3) * z - 1.666_665_5e-1) * z * r + r;
    let c = ((2.443_315_7e-5 * z - 1.388_731_6e-3) * z + 4.166_664_6e-2) * z * z - 0.5 * z + 1.0;
    match (k as i64).rem_euclid(4) {
        0 => (s, c),
        1 => (c, -s),
        2 => (-s, -c),
        _ => (-c, s),
    }
}

/// `a` wrapped to `[0, 2π)`. One or two additions for the values perception meets (within a
/// turn of the range); `rem_euclid`, a libm `fmodf` call, only beyond.
#[inline]
pub fn wrap_tau_f32(a: f32) -> f32 {
    const TAU: f32 = std::f32::consts::TAU;
    let r = if a < 0.0 {
        a + TAU
    } else if a >= TAU {
        a - TAU
    } else {
        return a;
    };
    let r = if (0.0..TAU).contains(&r) {
        r
    } else {
        a.rem_euclid(TAU)
    };
    // rem_euclid (and a + TAU for a tiny negative a) may round up to TAU itself.
    if r >= TAU { 0.0 } else { r }
}

/// The arc tangent of `y / x` in `(-π, π]`, with `atan2`'s quadrants (`atan2(0, 0) = 0`).
#[inline]
pub fn atan2_f32(y: f32, x: f32) -> f32 {
    let (ax, ay) = (x.abs(), y.abs());
    if ax == 0.0 && ay == 0.0 {
        return if x.is_sign_negative() { PI } else { 0.0 };
    }
    // First-octant angle of the larger over the smaller, then unfolded.
    let (num, den, swap) = if ay > ax {
        (ax, ay, true)
    } else {
        (ay, ax, false)
    };
    let t = num / den;
    // Cephes atanf on [0, 1]: shift by π/4 above tan(π/8).
    let (t, base) = if t > 0.414_213_57 {
        ((t - 1.0) / (t + 1.0), FRAC_PI_4)
    } else {
        (t, 0.0)
    };
    let z = t * t;
    let mut a = base
        + (((8.053_744_5e-2 * z - 1.387_768_6e-1) * z + 1.997_771_1e-1) * z - 3.333_295e-1) * z * t
        + t;
    if swap {
        a = FRAC_PI_2 - a;
    }
    if x < 0.0 {
        a = PI - a;
    }
    if y < 0.0 { -a } else { a }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sin_cos_matches_libm() {
        let mut worst = 0.0f32;
        for k in -200_000..=200_000 {
            let a = k as f32 * 1e-4;
            let (s, c) = sin_cos_f32(a);
            let (s0, c0) = (f64::from(a).sin() as f32, f64::from(a).cos() as f32);
            worst = worst.max((s - s0).abs()).max((c - c0).abs());
        }
        assert!(worst <= 2e-7, "worst {worst}");
        // The quadrant boundaries land on the right values.
        let (s, c) = sin_cos_f32(FRAC_PI_2);
        assert!((s - 1.0).abs() < 1e-7 && c.abs() < 1e-7);
        let (s, c) = sin_cos_f32(-PI);
        assert!(s.abs() < 1e-7 && (c + 1.0).abs() < 1e-7);
    }

    #[test]
    fn wrap_tau_agrees_with_rem_euclid() {
        const TAU: f32 = std::f32::consts::TAU;
        for k in -40_000..40_000 {
            let a = k as f32 * 1e-3;
            let want = {
                let r = a.rem_euclid(TAU);
                if r >= TAU { 0.0 } else { r }
            };
            let got = wrap_tau_f32(a);
            assert!((0.0..TAU).contains(&got), "{a} -> {got}");
            // Equal, or the same angle on either side of the 0 / 2π seam.
            let d = (got - want).abs();
            assert!(d <= 4e-6 || (TAU - d) <= 4e-6, "{a}: {got} vs {want}");
        }
        assert_eq!(wrap_tau_f32(-1e-9), 0.0);
        assert_eq!(wrap_tau_f32(TAU), 0.0);
        assert_eq!(wrap_tau_f32(1.0), 1.0);
    }

    #[test]
    fn atan2_matches_libm_in_every_quadrant() {
        let mut worst = 0.0f32;
        for k in 0..100_000 {
            let b = k as f64 * std::f64::consts::TAU / 100_000.0 - std::f64::consts::PI;
            for r in [1e-3, 0.7, 12.0] {
                let (y, x) = ((r * b.sin()) as f32, (r * b.cos()) as f32);
                let want = f64::from(y).atan2(f64::from(x));
                let got = f64::from(atan2_f32(y, x));
                // Compare on the circle: -π and π are the same bearing.
                let mut d = (got - want).abs();
                if d > std::f64::consts::PI {
                    d = std::f64::consts::TAU - d;
                }
                worst = worst.max(d as f32);
            }
        }
        assert!(worst <= 3e-7, "worst {worst}");
        assert_eq!(atan2_f32(0.0, 0.0), 0.0);
        assert_eq!(atan2_f32(0.0, -1.0), PI);
        assert_eq!(atan2_f32(1.0, 0.0), FRAC_PI_2);
        assert_eq!(atan2_f32(-1.0, 0.0), -FRAC_PI_2);
        assert_eq!(atan2_f32(0.0, 2.0), 0.0);
    }
}
