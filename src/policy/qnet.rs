//! A trained Q-network as plain numbers: the exchange format between the trainer
//! ([`crate::rl`]), the ONNX exporter and the tests.
//!
//! It is a stack of dense layers, ReLU between them, ending in one output per action. A dueling
//! network's `Q = V + (A - mean A)` combine is linear in the last hidden activations, so the
//! trainer folds it into the last layer exactly ([`QNetwork::fold_dueling`]) and the exported
//! graph is a plain MLP (one fewer ReduceMean/Sub/Add chain, and faster in tract). The input
//! scaling the trainer uses is folded into the first layer the same way, so the network's input
//! is the raw observation ([`crate::policy::Observation::to_array`]).

use super::{ACTIONS, LAYOUT_VERSION, OBS_LEN};
use serde::{Deserialize, Serialize};

/// Errors of a network's shape.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum QNetError {
    /// The layers do not chain, or the ends are not `OBS_LEN` in and `ACTIONS` out.
    #[error("Q-network layer {layer}: {why}")]
    Shape {
        /// Index of the offending layer.
        layer: usize,
        /// What is wrong.
        why: String,
    },
}

/// One dense layer `y = W x + b`, optionally followed by ReLU.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DenseLayer {
    /// Input width.
    pub inputs: usize,
    /// Output width.
    pub outputs: usize,
    /// Row-major `[outputs][inputs]` (PyTorch's and candle's `Linear` order).
    pub weights: Vec<f32>,
    /// `[outputs]`.
    pub bias: Vec<f32>,
    /// ReLU after the affine map.
    pub relu: bool,
}

impl DenseLayer {
    /// A layer with weights uniform in `±w` and biases uniform in `±b` (tests and benches).
    pub fn random(
        rng: &mut impl rand::Rng,
        inputs: usize,
        outputs: usize,
        relu: bool,
        (w, b): (f32, f32),
    ) -> DenseLayer {
        DenseLayer {
            inputs,
            outputs,
            weights: (0..inputs * outputs)
                .map(|_| rng.random_range(-w..w))
                .collect(),
            bias: (0..outputs).map(|_| rng.random_range(-b..b)).collect(),
            relu,
        }
    }

    /// `y = W x + b` (and ReLU) into `out` (length `outputs`).
    pub fn forward(&self, x: &[f32], out: &mut [f32]) {
        debug_assert_eq!(x.len(), self.inputs);
        debug_assert_eq!(out.len(), self.outputs);
        for (o, y) in out.iter_mut().enumerate() {
            let row = &self.weights[o * self.inputs..(o + 1) * self.inputs];
            let v = dot(row, x) + self.bias[o];
            *y = if self.relu { v.max(0.0) } else { v };
        }
    }
}

/// Dot product with eight independent accumulators, so it vectorises.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0f32; 8];
    let chunks = n / 8;
    for c in 0..chunks {
        let (x, y) = (&a[c * 8..c * 8 + 8], &b[c * 8..c * 8 + 8]);
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    let mut s = (acc[0] + acc[4]) + (acc[1] + acc[5]) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
    for k in chunks * 8..n {
        s += a[k] * b[k];
    }
    s
}

/// Checks that `layers` chain from `OBS_LEN` inputs with consistent weight and bias sizes;
/// returns the last layer's width, or the offending layer and why. Shared by the exchange
/// format and the trainer's checkpoint loader.
pub fn check_chain(layers: &[DenseLayer]) -> Result<usize, (usize, String)> {
    if layers.is_empty() {
        return Err((0, "the network has no layers".into()));
    }
    let mut width = OBS_LEN;
    for (i, l) in layers.iter().enumerate() {
        if l.inputs != width {
            return Err((i, format!("takes {} inputs, expected {width}", l.inputs)));
        }
        if l.weights.len() != l.inputs * l.outputs || l.bias.len() != l.outputs {
            return Err((
                i,
                format!(
                    "{} weights and {} biases for {}x{}",
                    l.weights.len(),
                    l.bias.len(),
                    l.outputs,
                    l.inputs
                ),
            ));
        }
        width = l.outputs;
    }
    Ok(width)
}

/// A Q-network: raw observation in, one Q-value per action out.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct QNetwork {
    /// The observation/action layout it was trained on ([`LAYOUT_VERSION`]).
    pub layout_version: u32,
    /// The layers, first to last; the last has `ACTIONS` outputs and no ReLU.
    pub layers: Vec<DenseLayer>,
}

impl QNetwork {
    /// Checks that the layers chain from `OBS_LEN` inputs to `ACTIONS` outputs.
    pub fn validate(&self) -> Result<(), QNetError> {
        let shape = |layer: usize, why: String| Err(QNetError::Shape { layer, why });
        let width =
            check_chain(&self.layers).map_err(|(layer, why)| QNetError::Shape { layer, why })?;
        if let Some(i) = self
            .layers
            .iter()
            .position(|l| l.weights.iter().chain(&l.bias).any(|v| !v.is_finite()))
        {
            return shape(i, "has a non-finite parameter".into());
        }
        let last = self.layers.len() - 1;
        if width != ACTIONS || self.layers[last].relu {
            return shape(
                last,
                format!("must end in {ACTIONS} linear outputs (has {width})"),
            );
        }
        Ok(())
    }

    /// Q-values for one observation (`[x_d, y_d, z_d, d_0..d_7]`).
    pub fn q_values(&self, obs: &[f32; OBS_LEN]) -> [f32; ACTIONS] {
        let mut a: Vec<f32> = obs.to_vec();
        let mut b = Vec::new();
        for l in &self.layers {
            b.clear();
            b.resize(l.outputs, 0.0);
            l.forward(&a, &mut b);
            std::mem::swap(&mut a, &mut b);
        }
        let mut q = [0.0; ACTIONS];
        q.copy_from_slice(&a[..ACTIONS]);
        q
    }

    /// Scales input `i` by `scale[i]` inside the first layer (`W diag(s)`), so the network can
    /// take the raw observation where training used scaled inputs.
    pub fn fold_input_scale(&mut self, scale: &[f32; OBS_LEN]) {
        let l = &mut self.layers[0];
        for o in 0..l.outputs {
            for (i, s) in scale.iter().enumerate() {
                l.weights[o * l.inputs + i] *= s;
            }
        }
    }

    /// Builds the folded network of a dueling Q-network.
    ///
    /// `trunk` are the shared layers; `value_stream`/`adv_stream` the hidden layers of each
    /// stream (may be empty), `value` (1 output) and `advantage` (`ACTIONS` outputs) their linear
    /// heads. `Q_a = V + A_a - mean(A)` is linear in the streams' last activations, so with
    /// both streams' hidden layers run side by side (block-diagonal) the last layer is
    /// `W_a = [w_v, W_A[a] - mean_rows(W_A)]`, `b_a = b_v + b_A[a] - mean(b_A)`: exact.
    pub fn fold_dueling(
        trunk: &[DenseLayer],
        value_stream: &[DenseLayer],
        value: &DenseLayer,
        adv_stream: &[DenseLayer],
        advantage: &DenseLayer,
    ) -> Result<QNetwork, QNetError> {
        if value_stream.len() != adv_stream.len() {
            return Err(QNetError::Shape {
                layer: trunk.len(),
                why: "value and advantage streams differ in depth".into(),
            });
        }
        let mut layers: Vec<DenseLayer> = trunk.to_vec();
        // Hidden stream layers, side by side: input is [h_v; h_a] (or the trunk's h for the
        // first, shared by both).
        for (k, (v, a)) in value_stream.iter().zip(adv_stream).enumerate() {
            let first = k == 0;
            let inputs = if first { v.inputs } else { v.inputs + a.inputs };
            let outputs = v.outputs + a.outputs;
            let mut w = vec![0.0; outputs * inputs];
            for o in 0..v.outputs {
                for i in 0..v.inputs {
                    w[o * inputs + i] = v.weights[o * v.inputs + i];
                }
            }
            let off = if first { 0 } else { v.inputs };
            for o in 0..a.outputs {
                for i in 0..a.inputs {
                    w[(v.outputs + o) * inputs + off + i] = a.weights[o * a.inputs + i];
                }
            }
            let mut bias = v.bias.clone();
            bias.extend_from_slice(&a.bias);
            layers.push(DenseLayer {
                inputs,
                outputs,
                weights: w,
                bias,
                relu: true,
            });
        }
        let split = !value_stream.is_empty();
        let (vi, ai) = (value.inputs, advantage.inputs);
        let inputs = if split { vi + ai } else { vi };
        let na = advantage.outputs;
        let mut w = vec![0.0; na * inputs];
        let mut bias = vec![0.0; na];
        let mean_b = advantage.bias.iter().sum::<f32>() / na as f32;
        for o in 0..na {
            for i in 0..vi {
                w[o * inputs + i] += value.weights[i];
            }
            let off = if split { vi } else { 0 };
            for i in 0..ai {
                let mean_w =
                    (0..na).map(|r| advantage.weights[r * ai + i]).sum::<f32>() / na as f32;
                w[o * inputs + off + i] += advantage.weights[o * ai + i] - mean_w;
            }
            bias[o] = value.bias[0] + advantage.bias[o] - mean_b;
        }
        layers.push(DenseLayer {
            inputs,
            outputs: na,
            weights: w,
            bias,
            relu: false,
        });
        let net = QNetwork {
            layout_version: LAYOUT_VERSION,
            layers,
        };
        net.validate()?;
        Ok(net)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn layer(rng: &mut ChaCha8Rng, inputs: usize, outputs: usize, relu: bool) -> DenseLayer {
        DenseLayer::random(rng, inputs, outputs, relu, (0.5, 0.5))
    }

    fn run(layers: &[DenseLayer], x: &[f32]) -> Vec<f32> {
        let mut a = x.to_vec();
        for l in layers {
            let mut b = vec![0.0; l.outputs];
            l.forward(&a, &mut b);
            a = b;
        }
        a
    }

    #[test]
    fn dot_matches_naive_sum() {
        let a: Vec<f32> = (0..19).map(|i| i as f32 * 0.25 - 2.0).collect();
        let b: Vec<f32> = (0..19).map(|i| 1.0 - i as f32 * 0.1).collect();
        let naive: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dot(&a, &b) - naive).abs() < 1e-4);
    }

    #[test]
    fn folded_dueling_equals_v_plus_centred_a() {
        // GIVEN a dueling net with a shared trunk and one hidden layer per stream
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let trunk = vec![layer(&mut rng, OBS_LEN, 16, true)];
        let vs = vec![layer(&mut rng, 16, 8, true)];
        let as_ = vec![layer(&mut rng, 16, 12, true)];
        let v = layer(&mut rng, 8, 1, false);
        let a = layer(&mut rng, 12, ACTIONS, false);
        let net = QNetwork::fold_dueling(&trunk, &vs, &v, &as_, &a).unwrap();
        for _ in 0..20 {
            let x: [f32; OBS_LEN] = std::array::from_fn(|_| rng.random_range(-3.0..3.0));
            // WHEN computed both ways
            let h = run(&trunk, &x);
            let vv = run(&[vs[0].clone(), v.clone()], &h)[0];
            let aa = run(&[as_[0].clone(), a.clone()], &h);
            let mean = aa.iter().sum::<f32>() / ACTIONS as f32;
            let q = net.q_values(&x);
            // THEN they agree
            for k in 0..ACTIONS {
                assert!((q[k] - (vv + aa[k] - mean)).abs() < 1e-4, "{k}");
            }
        }
        // AND without stream layers too
        let v0 = layer(&mut rng, 16, 1, false);
        let a0 = layer(&mut rng, 16, ACTIONS, false);
        let net0 = QNetwork::fold_dueling(&trunk, &[], &v0, &[], &a0).unwrap();
        let x = [0.3f32; OBS_LEN];
        let h = run(&trunk, &x);
        let vv = run(std::slice::from_ref(&v0), &h)[0];
        let aa = run(std::slice::from_ref(&a0), &h);
        let mean = aa.iter().sum::<f32>() / ACTIONS as f32;
        let q = net0.q_values(&x);
        for k in 0..ACTIONS {
            assert!((q[k] - (vv + aa[k] - mean)).abs() < 1e-4);
        }
    }

    #[test]
    fn input_scale_folds_exactly_and_shapes_are_checked() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut net = QNetwork {
            layout_version: LAYOUT_VERSION,
            layers: vec![
                layer(&mut rng, OBS_LEN, 8, true),
                layer(&mut rng, 8, ACTIONS, false),
            ],
        };
        net.validate().unwrap();
        let scale: [f32; OBS_LEN] = std::array::from_fn(|i| 0.1 * (i + 1) as f32);
        let x: [f32; OBS_LEN] = std::array::from_fn(|i| i as f32 - 4.0);
        let xs: [f32; OBS_LEN] = std::array::from_fn(|i| x[i] * scale[i]);
        let before = net.q_values(&xs);
        net.fold_input_scale(&scale);
        let after = net.q_values(&x);
        for k in 0..ACTIONS {
            assert!((before[k] - after[k]).abs() < 1e-4);
        }
        // A broken chain is named by layer
        let mut bad = net.clone();
        bad.layers[1].inputs = 7;
        assert!(matches!(
            bad.validate(),
            Err(QNetError::Shape { layer: 1, .. })
        ));
        let mut relu_out = net.clone();
        relu_out.layers[1].relu = true;
        assert!(relu_out.validate().is_err());
        let mut nan = net;
        nan.layers[0].bias[0] = f32::NAN;
        assert!(
            nan.validate()
                .unwrap_err()
                .to_string()
                .contains("non-finite")
        );
    }
}

/// A [`QNetwork`] as a [`Policy`](crate::policy::Policy), in pure Rust (the reference the ONNX/tract policy is checked
/// against, and the trainer's greedy evaluator). Preferences are the Q-values.
#[derive(Clone, Debug)]
pub struct QNetworkPolicy {
    net: QNetwork,
    name: String,
}

impl QNetworkPolicy {
    /// Wraps a network after checking its shape and layout version.
    pub fn new(net: QNetwork, name: impl Into<String>) -> Result<Self, QNetError> {
        net.validate()?;
        if net.layout_version != LAYOUT_VERSION {
            return Err(QNetError::Shape {
                layer: 0,
                why: format!(
                    "trained on observation layout {}, this build uses {LAYOUT_VERSION}",
                    net.layout_version
                ),
            });
        }
        Ok(QNetworkPolicy {
            net,
            name: name.into(),
        })
    }
}

impl super::Policy for QNetworkPolicy {
    fn name(&self) -> &str {
        &self.name
    }
    fn act(&mut self, obs: &super::Observation) -> super::Action {
        let q = self.net.q_values(&obs.to_array());
        let best = (0..ACTIONS).fold(0, |b, i| if q[i] > q[b] { i } else { b });
        super::Action::ALL[best]
    }
    fn preferences(&mut self, obs: &super::Observation) -> [f32; ACTIONS] {
        self.net.q_values(&obs.to_array())
    }
}
