//! A batch-1 executor for plain dense/ReLU Q-networks, the shape every relax model has.
//!
//! tract runs any ONNX graph, but for an 11-64-64-8 network its per-node machinery (plan
//! walk, activation packing, scratch set-up) costs about 14 us a decision here while the
//! arithmetic is about 5k multiply-adds. [`DenseKernel`] does only the arithmetic: outputs in
//! blocks of eight whose sums stay in registers while the block's weights stream past (a loop
//! the compiler vectorises), no allocation per call, and the inputs that ReLU left at zero
//! skipped. [`crate::policy::OnnxPolicy`] only uses it for a
//! graph it could read as such a chain and whose answers matched tract's on probe inputs.

use super::{ACTIONS, OBS_LEN, QNetError, QNetwork};

/// Output lanes per step: the column loops work on `[f32; LANES]` chunks.
const LANES: usize = 8;

/// One layer, stored for the block-wise product.
#[derive(Clone, Debug)]
struct Layer {
    inputs: usize,
    /// Outputs rounded up to a multiple of [`LANES`]; the padding weights and biases are 0.
    stride: usize,
    /// `w[b * inputs + i][k]` = weight from input `i` to output `b * LANES + k`: each block of
    /// outputs reads its weights front to back.
    w: Vec<[f32; LANES]>,
    bias: Vec<f32>,
    relu: bool,
}

/// A validated [`QNetwork`] prepared for fast batch-1 evaluation (see the module docs).
#[derive(Clone, Debug)]
pub struct DenseKernel {
    layers: Vec<Layer>,
    /// Ping-pong activations, each as wide as the widest padded layer.
    a: Vec<f32>,
    b: Vec<f32>,
    /// The non-zero inputs of the layer being computed: (index, value).
    nz: Vec<(u32, f32)>,
}

impl DenseKernel {
    /// Prepares `net`; refuses one that [`QNetwork::validate`] refuses.
    pub fn new(net: &QNetwork) -> Result<DenseKernel, QNetError> {
        net.validate()?;
        let layers: Vec<Layer> = net
            .layers
            .iter()
            .map(|l| {
                let stride = l.outputs.div_ceil(LANES) * LANES;
                let mut w = vec![[0.0; LANES]; l.inputs * stride / LANES];
                for o in 0..l.outputs {
                    for i in 0..l.inputs {
                        w[(o / LANES) * l.inputs + i][o % LANES] = l.weights[o * l.inputs + i];
                    }
                }
                let mut bias = vec![0.0; stride];
                bias[..l.outputs].copy_from_slice(&l.bias);
                Layer {
                    inputs: l.inputs,
                    stride,
                    w,
                    bias,
                    relu: l.relu,
                }
            })
            .collect();
        let width = layers
            .iter()
            .map(|l| l.stride)
            .max()
            .unwrap_or(0)
            .max(OBS_LEN);
        Ok(DenseKernel {
            layers,
            a: vec![0.0; width],
            b: vec![0.0; width],
            nz: Vec::with_capacity(width),
        })
    }

    /// The Q-values for one raw observation; the same numbers as [`QNetwork::q_values`] up to
    /// the order of the float additions.
    pub fn q_values(&mut self, obs: &[f32; OBS_LEN]) -> [f32; ACTIONS] {
        let (mut x, mut y) = (std::mem::take(&mut self.a), std::mem::take(&mut self.b));
        x[..OBS_LEN].copy_from_slice(obs);
        for l in &self.layers {
            forward(l, &x, &mut self.nz, &mut y);
            std::mem::swap(&mut x, &mut y);
        }
        let mut q = [0.0; ACTIONS];
        // `validate` made the last layer ACTIONS wide.
        q.copy_from_slice(&x[..ACTIONS]);
        (self.a, self.b) = (x, y);
        q
    }
}

/// `y = W x + b` (then ReLU) over the padded width, one block of [`LANES`] outputs at a time
/// with its sums in registers, over the non-zero inputs only.
fn forward(l: &Layer, x: &[f32], nz: &mut Vec<(u32, f32)>, y: &mut [f32]) {
    nz.clear();
    // A zero input adds nothing (the weights are finite): after ReLU about half are zero.
    nz.extend(
        x[..l.inputs]
            .iter()
            .enumerate()
            .filter(|(_, v)| **v != 0.0)
            .map(|(i, &v)| (i as u32, v)),
    );
    let (ys, _) = y[..l.stride].as_chunks_mut::<LANES>();
    let (bs, _) = l.bias.as_chunks::<LANES>();
    for ((yv, bv), w) in ys.iter_mut().zip(bs).zip(l.w.chunks_exact(l.inputs)) {
        let mut acc = *bv;
        for &(i, xi) in nz.iter() {
            let c = &w[i as usize];
            for k in 0..LANES {
                acc[k] += xi * c[k];
            }
        }
        if l.relu {
            for v in &mut acc {
                *v = v.max(0.0);
            }
        }
        *yv = acc;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::{DenseLayer, LAYOUT_VERSION};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn net(seed: u64, widths: &[usize]) -> QNetwork {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut layers = Vec::new();
        let mut inputs = OBS_LEN;
        for (k, &w) in widths.iter().chain(&[ACTIONS]).enumerate() {
            let relu = k < widths.len();
            layers.push(DenseLayer::random(&mut rng, inputs, w, relu, (0.4, 0.2)));
            inputs = w;
        }
        QNetwork {
            layout_version: LAYOUT_VERSION,
            layers,
        }
    }

    #[test]
    fn matches_the_reference_network_for_odd_and_lane_sized_widths() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for widths in [&[64, 64][..], &[13], &[5, 9, 17], &[128, 128]] {
            let n = net(widths.len() as u64, widths);
            let mut k = DenseKernel::new(&n).unwrap();
            for _ in 0..200 {
                let mut obs = [0.0f32; OBS_LEN];
                for (i, v) in obs.iter_mut().enumerate() {
                    // Some exact zeros, so the skipped columns are exercised at the input too.
                    *v = if rng.random_bool(0.2) {
                        0.0
                    } else if i < 3 {
                        rng.random_range(-20.0..20.0)
                    } else {
                        rng.random_range(0.0..12.0)
                    };
                }
                let (want, got) = (n.q_values(&obs), k.q_values(&obs));
                // The tolerance the ONNX loader applies (PROBE_TOLERANCE).
                let scale = want.iter().fold(1.0f32, |m, q| m.max(q.abs()));
                for (a, b) in want.iter().zip(&got) {
                    assert!(
                        (a - b).abs() <= 1e-5 * scale,
                        "{widths:?}: {want:?} vs {got:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn an_invalid_network_is_refused() {
        let mut n = net(1, &[16]);
        n.layers[1].relu = true;
        assert!(DenseKernel::new(&n).is_err());
        let mut n = net(1, &[16]);
        n.layers[0].bias[3] = f32::NAN;
        assert!(DenseKernel::new(&n).is_err());
    }

    #[test]
    fn a_nan_observation_gives_nan_not_a_confident_move() {
        let n = net(2, &[32, 32]);
        let mut k = DenseKernel::new(&n).unwrap();
        let mut obs = [1.0f32; OBS_LEN];
        obs[4] = f32::NAN;
        let q = k.q_values(&obs);
        // ReLU's max(NaN, 0) is 0 in Rust, as in tract: the NaN may be clipped, never invented.
        let r = n.q_values(&obs);
        for (a, b) in q.iter().zip(&r) {
            assert!(a.is_nan() == b.is_nan() && (a.is_nan() || (a - b).abs() <= 1e-4));
        }
    }
}
