//! Exact Euclidean distance transform in linear time (Felzenszwalb and Huttenlocher, "Distance
//! Transforms of Sampled Functions", 2012): for every cell, the squared distance between its centre
//! and the nearest site cell's centre.

/// Squared distance reported for cells when the grid has no site at all, cells².
pub const NO_SITE: f64 = f64::INFINITY;

// A large finite stand-in for infinity inside the lower envelope: true infinities would make the
// parabola intersections NaN. 1e20 is far above any squared distance on a grid that fits in memory.
const BIG: f64 = 1e20;

/// Squared Euclidean distance transform, in cells², of a `width x height` row-major mask
/// (`sites[row * width + col]`). Cells with no site anywhere get [`NO_SITE`].
///
/// # Panics
/// If `sites.len() != width * height` (a caller bug, not data).
pub fn squared_edt(sites: &[bool], width: usize, height: usize) -> Vec<f64> {
    assert_eq!(sites.len(), width * height, "mask size");
    let mut d: Vec<f64> = sites.iter().map(|&s| if s { 0.0 } else { BIG }).collect();
    let n = width.max(height);
    let mut f = vec![0.0; n];
    let mut out = vec![0.0; n];
    let mut v = vec![0usize; n];
    let mut z = vec![0.0; n + 1];
    // Columns first.
    for col in 0..width {
        for row in 0..height {
            f[row] = d[row * width + col];
        }
        edt_1d(&f[..height], &mut out[..height], &mut v, &mut z);
        for row in 0..height {
            d[row * width + col] = out[row];
        }
    }
    // Then rows.
    for row in 0..height {
        let line = &mut d[row * width..(row + 1) * width];
        f[..width].copy_from_slice(line);
        edt_1d(&f[..width], &mut out[..width], &mut v, &mut z);
        line.copy_from_slice(&out[..width]);
    }
    for x in &mut d {
        if *x >= BIG * 0.5 {
            *x = NO_SITE;
        }
    }
    d
}

/// Euclidean distance transform in metres: `sqrt(squared_edt) * resolution`.
pub fn edt_m(sites: &[bool], width: usize, height: usize, resolution: f64) -> Vec<f64> {
    squared_edt(sites, width, height)
        .into_iter()
        .map(|d2| d2.sqrt() * resolution)
        .collect()
}

/// 1-D lower envelope of parabolas `f[q] + (p - q)²`.
fn edt_1d(f: &[f64], d: &mut [f64], v: &mut [usize], z: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    for q in 1..n {
        let qf = q as f64;
        let mut s;
        loop {
            let p = v[k];
            let pf = p as f64;
            s = ((f[q] + qf * qf) - (f[p] + pf * pf)) / (2.0 * qf - 2.0 * pf);
            // z[0] is -inf and s is finite, so this stops at k = 0 at the latest.
            if s <= z[k] {
                k -= 1;
            } else {
                break;
            }
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for (q, out) in d.iter_mut().enumerate() {
        let qf = q as f64;
        while z[k + 1] < qf {
            k += 1;
        }
        let p = v[k] as f64;
        *out = (qf - p) * (qf - p) + f[v[k]];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn brute(sites: &[bool], w: usize, h: usize) -> Vec<f64> {
        let mut out = vec![NO_SITE; w * h];
        for r in 0..h {
            for c in 0..w {
                for rr in 0..h {
                    for cc in 0..w {
                        if sites[rr * w + cc] {
                            let dx = c as f64 - cc as f64;
                            let dy = r as f64 - rr as f64;
                            out[r * w + c] = out[r * w + c].min(dx * dx + dy * dy);
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn matches_brute_force_on_random_grids() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for trial in 0..200 {
            let w = rng.random_range(1..14);
            let h = rng.random_range(1..14);
            let p: f64 = [0.02, 0.1, 0.3, 0.7][trial % 4];
            let sites: Vec<bool> = (0..w * h).map(|_| rng.random_bool(p)).collect();
            let fast = squared_edt(&sites, w, h);
            let slow = brute(&sites, w, h);
            assert_eq!(fast, slow, "trial {trial} {w}x{h}");
        }
    }

    #[test]
    fn empty_mask_is_no_site_and_metres_scale() {
        assert!(squared_edt(&[false; 6], 3, 2).iter().all(|&d| d == NO_SITE));
        let mut s = vec![false; 25];
        s[0] = true;
        let m = edt_m(&s, 5, 5, 0.1);
        assert!((m[24] - (32.0f64).sqrt() * 0.1).abs() < 1e-12);
        assert_eq!(m[0], 0.0);
    }
}
