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

/// A cell code of [`CodedDistances`]: an index into its palette, the largest value meaning +inf.
pub trait DistanceCode: Copy + Eq + std::fmt::Debug {
    /// The code of an infinite (or not finite) distance.
    const FAR: Self;
    /// The code of palette entry `i` (`i` below `FAR`'s index).
    fn from_index(i: usize) -> Self;
    /// The palette entry this code names.
    fn index(self) -> usize;
}

impl DistanceCode for u8 {
    const FAR: Self = u8::MAX;
    fn from_index(i: usize) -> Self {
        i as u8
    }
    #[inline]
    fn index(self) -> usize {
        usize::from(self)
    }
}

impl DistanceCode for u16 {
    const FAR: Self = u16::MAX;
    fn from_index(i: usize) -> Self {
        i as u16
    }
    #[inline]
    fn index(self) -> usize {
        usize::from(self)
    }
}

/// A grid's distances as a code a cell into a palette of their distinct values: a distance
/// field takes few distinct values (the distances between cell centres are square roots of
/// whole numbers of cells²), so a cell is a byte or two, not four, and reads back the very
/// value it was made from. Where there are too many distinct values for the code, the plain
/// floats.
#[derive(Clone, Debug, PartialEq)]
pub enum CodedDistances<C> {
    /// Each cell's index into `values` (sorted, distinct, finite); [`DistanceCode::FAR`] for +inf.
    Coded {
        /// One code a cell.
        codes: Vec<C>,
        /// The distinct finite values.
        values: Vec<f32>,
    },
    /// Plain floats: more distinct values than the code can name.
    Plain(Vec<f32>),
}

impl<C: DistanceCode> CodedDistances<C> {
    /// The `n` values `value(0..n)`; a value that is not finite reads back as +inf. `value` is
    /// called twice a cell, so that no array of floats is held while the codes are made.
    pub fn from_fn(n: usize, value: impl Fn(usize) -> f32) -> Self {
        let mut distinct = std::collections::HashSet::new();
        for i in 0..n {
            let v = value(i);
            if v.is_finite() {
                // +0.0 and -0.0 are one distance.
                distinct.insert((v + 0.0).to_bits());
                if distinct.len() >= C::FAR.index() {
                    return CodedDistances::Plain(
                        (0..n)
                            .map(|i| {
                                let v = value(i);
                                if v.is_finite() {
                                    v + 0.0
                                } else {
                                    f32::INFINITY
                                }
                            })
                            .collect(),
                    );
                }
            }
        }
        let mut values: Vec<f32> = distinct.into_iter().map(f32::from_bits).collect();
        values.sort_by(f32::total_cmp);
        let codes = (0..n)
            .map(|i| {
                let v = value(i);
                if v.is_finite() {
                    // Invariant: every finite value is in `values`, which has fewer than FAR.
                    let k = values.binary_search_by(|x| x.total_cmp(&(v + 0.0)));
                    C::from_index(k.unwrap_or(0))
                } else {
                    C::FAR
                }
            })
            .collect();
        CodedDistances::Coded { codes, values }
    }

    /// The distance of cell `i`.
    #[inline]
    pub fn get(&self, i: usize) -> f32 {
        match self {
            CodedDistances::Coded { codes, values } => {
                let c = codes[i];
                if c == C::FAR {
                    f32::INFINITY
                } else {
                    values[c.index()]
                }
            }
            CodedDistances::Plain(d) => d[i],
        }
    }

    /// Whether the cells are coded (not plain floats).
    pub fn is_coded(&self) -> bool {
        matches!(self, CodedDistances::Coded { .. })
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

    #[test]
    fn coded_distances_read_back_every_value_and_fall_back_to_floats() {
        // GIVEN the distances of a 40 x 30 field with one site, two cells that are not finite
        // and a negative zero
        let (w, h) = (40, 30);
        let mut sites = vec![false; w * h];
        sites[7 * w + 11] = true;
        let mut d: Vec<f32> = edt_m(&sites, w, h, 0.1).iter().map(|&v| v as f32).collect();
        d[3] = f32::INFINITY;
        d[4] = f32::NAN;
        d[5] = -0.0;
        // WHEN coded with a byte and with two bytes a cell
        let small = CodedDistances::<u8>::from_fn(d.len(), |i| d[i]);
        let wide = CodedDistances::<u16>::from_fn(d.len(), |i| d[i]);
        // THEN two bytes name them all and a byte does not (more than 254 distinct values)
        assert!(wide.is_coded());
        assert!(!small.is_coded());
        for (i, &v) in d.iter().enumerate() {
            let want = if v.is_finite() {
                v + 0.0
            } else {
                f32::INFINITY
            };
            assert_eq!(wide.get(i).to_bits(), want.to_bits(), "cell {i}");
            assert_eq!(small.get(i).to_bits(), want.to_bits(), "cell {i}");
        }
    }
}
