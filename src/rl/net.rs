//! The trainer's Q-network: a small MLP with hand-written batched forward and backward passes,
//! Adam, and the Huber loss.
//!
//! Our own code rather than a tensor crate so a training run is bit-deterministic from its seed
//! whatever the machine's thread count: everything runs on one thread and every sum is taken in
//! a fixed order. The one matrix kernel vectorises across independent outputs (never inside a
//! sum) and uses no FMA, so its AVX and SSE builds give the same bits. Inside, activations are
//! feature-major (`[unit][sample]`) so every inner loop runs along the batch.
//!
//! Layout: trunk layers `OBS_LEN -> hidden[0] -> ... -> hidden[n-1]`, each dense + ReLU, then one
//! linear head. For a dueling net the head has `1 + ACTIONS` outputs, row 0 the value `V` and
//! rows `1..` the advantages `A`, and `Q = V + A - mean(A)`; for a plain DQN it has `ACTIONS`
//! outputs, the Q-values. Weights are row-major `[out][in]` like [`DenseLayer`], so
//! [`QNet::to_qnetwork`] hands the exported network over as is (dueling folded exactly by
//! [`QNetwork::fold_dueling`]).

use crate::policy::qnet::dot;
use crate::policy::{ACTIONS, DenseLayer, LAYOUT_VERSION, OBS_LEN, QNetError, QNetwork};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Errors of a network checkpoint or its export.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NetError {
    /// A checkpoint's layers do not chain, or do not match their declared shape.
    #[error("Q-network checkpoint, layer {layer}: {why}")]
    Shape {
        /// Index of the offending layer (the head is the last).
        layer: usize,
        /// What is wrong.
        why: String,
    },
    /// The exported network is invalid (e.g. a non-finite parameter after divergence).
    #[error("exporting the Q-network: {0}")]
    Export(#[from] QNetError),
}

/// Shape of the Q-network.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NetConfig {
    /// Widths of the ReLU trunk layers, first to last (units; each >= 1; default `[64, 64]`).
    pub hidden: Vec<usize>,
    /// Dueling head (`Q = V + A - mean A`, the paper's D3QN) instead of a plain Q head
    /// (default `true`).
    pub dueling: bool,
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            hidden: vec![64, 64],
            dueling: true,
        }
    }
}

/// The Q-network being trained. Parameters are private so the layer chain stays consistent;
/// deserialising checks it ([`NetError::Shape`]).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(try_from = "QNetParts")]
pub struct QNet {
    /// Dueling head (row 0 of the head is `V`).
    dueling: bool,
    /// Trunk layers (ReLU) then the linear head.
    layers: Vec<DenseLayer>,
}

/// The unchecked serialised form of a [`QNet`].
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct QNetParts {
    dueling: bool,
    layers: Vec<DenseLayer>,
}

impl TryFrom<QNetParts> for QNet {
    type Error = NetError;

    fn try_from(p: QNetParts) -> Result<QNet, NetError> {
        let shape = |layer: usize, why: String| Err(NetError::Shape { layer, why });
        let width = crate::policy::qnet::check_chain(&p.layers)
            .map_err(|(layer, why)| NetError::Shape { layer, why })?;
        let last = p.layers.len() - 1;
        if let Some(i) = (0..=last).find(|&i| p.layers[i].relu != (i != last)) {
            return shape(i, "ReLU on the head or missing in the trunk".into());
        }
        let want = head_outputs(p.dueling);
        if width != want {
            return shape(last, format!("head has {width} outputs, expected {want}"));
        }
        Ok(QNet {
            dueling: p.dueling,
            layers: p.layers,
        })
    }
}

/// Outputs of the head: `V` and the advantages, or the Q-values.
fn head_outputs(dueling: bool) -> usize {
    if dueling { ACTIONS + 1 } else { ACTIONS }
}

/// Uniform init in `[-limit, limit]`, zero biases.
fn init_layer(
    rng: &mut ChaCha8Rng,
    inputs: usize,
    outputs: usize,
    limit: f32,
    relu: bool,
) -> DenseLayer {
    DenseLayer {
        inputs,
        outputs,
        weights: (0..inputs * outputs)
            .map(|_| rng.random_range(-limit..=limit))
            .collect(),
        bias: vec![0.0; outputs],
        relu,
    }
}

/// The per-layer outputs of one batched forward pass, kept for [`QNet::backward`]. Reuse one
/// value across calls: its buffers only grow, so after the first call at the largest batch a
/// forward pass allocates nothing.
#[derive(Clone, Debug, Default)]
pub struct Activations {
    /// Batch size of the last forward pass.
    b: usize,
    /// The input, feature-major `OBS_LEN x b` (the first layer's weight gradient needs it).
    x: Vec<f32>,
    /// Output of each layer (post-ReLU in the trunk, raw head), feature-major `outputs x b`.
    outs: Vec<Vec<f32>>,
    /// Q-values, `b x ACTIONS`.
    q: Vec<f32>,
}

impl Activations {
    /// The Q-values of the last forward pass, `b x ACTIONS` row-major.
    pub fn q(&self) -> &[f32] {
        &self.q
    }

    /// Batch size of the last forward pass.
    pub fn batch(&self) -> usize {
        self.b
    }
}

/// Gradient of one layer: same shapes as its [`DenseLayer`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LayerGrads {
    /// `dLoss/dW`, row-major `[outputs][inputs]`.
    pub weights: Vec<f32>,
    /// `dLoss/db`, `[outputs]`.
    pub bias: Vec<f32>,
}

/// Gradients of all of a [`QNet`]'s parameters (also the shape of Adam's moments).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Grads {
    /// One per layer of the net, trunk first, head last.
    pub layers: Vec<LayerGrads>,
    /// Backward scratch: gradient w.r.t. the current layer's output (feature-major).
    #[serde(skip)]
    dy: Vec<f32>,
    /// Backward scratch: gradient w.r.t. the current layer's input.
    #[serde(skip)]
    dx: Vec<f32>,
    /// Backward scratch: the current layer's weights transposed.
    #[serde(skip)]
    wt: Vec<f32>,
    /// Backward scratch: the current layer's input, batch-major.
    #[serde(skip)]
    xr: Vec<f32>,
}

impl Grads {
    /// All-zero gradients shaped like `net`.
    pub fn zeros(net: &QNet) -> Grads {
        let mut g = Grads::default();
        g.reset(net);
        g
    }

    /// Reshapes to `net` (allocating only on a shape change) and zeroes.
    fn reset(&mut self, net: &QNet) {
        self.layers
            .resize_with(net.layers.len(), LayerGrads::default);
        for (g, l) in self.layers.iter_mut().zip(&net.layers) {
            g.weights.clear();
            g.weights.resize(l.weights.len(), 0.0);
            g.bias.clear();
            g.bias.resize(l.bias.len(), 0.0);
        }
    }

    /// Global L2 norm over every parameter's gradient.
    pub fn norm(&self) -> f32 {
        let mut s = 0.0f64;
        for l in &self.layers {
            s += dot(&l.weights, &l.weights) as f64;
            s += dot(&l.bias, &l.bias) as f64;
        }
        s.sqrt() as f32
    }
}

/// One `R x S` tile of [`gemm`]. Every output is summed as
/// `0 + a[r][0] m[0][s] + a[r][1] m[1][s] + ...` whatever the tile shape or SIMD width, so a
/// batch gives bit-identical results to its samples one at a time and on every x86-64; the `S`
/// lanes are element-wise, so LLVM vectorises them without reordering any sum.
#[inline(always)]
fn tile<const R: usize, const S: usize>(
    a: &[f32],
    r0: usize,
    s0: usize,
    k_len: usize,
    m: &[f32],
    cols: usize,
    c: &mut [f32],
) {
    let rows: [&[f32]; R] = std::array::from_fn(|rr| &a[(r0 + rr) * k_len..(r0 + rr + 1) * k_len]);
    let mut acc = [[0.0f32; S]; R];
    for k in 0..k_len {
        let row = &m[k * cols + s0..k * cols + s0 + S];
        for (acc, arow) in acc.iter_mut().zip(&rows) {
            let w = arow[k];
            for (acc, x) in acc.iter_mut().zip(row) {
                *acc += w * x;
            }
        }
    }
    for (rr, acc) in acc.iter().enumerate() {
        c[(r0 + rr) * cols + s0..(r0 + rr) * cols + s0 + S].copy_from_slice(acc);
    }
}

/// One band of `R` rows of [`gemm`]: `S`-wide tiles, then 8-wide, then single columns.
#[inline(always)]
fn band<const R: usize, const S: usize>(
    a: &[f32],
    r0: usize,
    k_len: usize,
    m: &[f32],
    cols: usize,
    c: &mut [f32],
) {
    let mut s = 0;
    while s + S <= cols {
        tile::<R, S>(a, r0, s, k_len, m, cols, c);
        s += S;
    }
    while s + 8 <= cols {
        tile::<R, 8>(a, r0, s, k_len, m, cols, c);
        s += 8;
    }
    while s < cols {
        tile::<R, 1>(a, r0, s, k_len, m, cols, c);
        s += 1;
    }
}

/// [`gemm`], register-blocked 4 x `S`.
#[inline(always)]
fn gemm_blocked<const S: usize>(
    a: &[f32],
    rows: usize,
    k_len: usize,
    m: &[f32],
    cols: usize,
    c: &mut [f32],
) {
    let mut r = 0;
    while r + 4 <= rows {
        band::<4, S>(a, r, k_len, m, cols, c);
        r += 4;
    }
    while r < rows {
        band::<1, S>(a, r, k_len, m, cols, c);
        r += 1;
    }
}

/// [`gemm`] compiled for AVX: twice the lanes, and (no FMA) the very same roundings.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn gemm_avx(a: &[f32], rows: usize, k_len: usize, m: &[f32], cols: usize, c: &mut [f32]) {
    gemm_blocked::<16>(a, rows, k_len, m, cols, c);
}

/// Row-major matrix product `C = A M`: `a` is `rows x k_len`, `m` is `k_len x cols`, `c`
/// (overwritten) is `rows x cols`. Uses AVX when the CPU has it; the result is bit-identical
/// either way.
fn gemm(a: &[f32], rows: usize, k_len: usize, m: &[f32], cols: usize, c: &mut [f32]) {
    assert!(
        a.len() == rows * k_len && m.len() == k_len * cols && c.len() == rows * cols,
        "gemm: shapes"
    );
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU supports AVX, checked just above.
        unsafe { gemm_avx(a, rows, k_len, m, cols, c) };
        return;
    }
    gemm_blocked::<8>(a, rows, k_len, m, cols, c);
}

/// Batched dense layer, feature-major: `yt = W xt + b` (and ReLU); `xt` is `inputs x b`,
/// `yt` is `outputs x b`.
fn dense_forward(l: &DenseLayer, xt: &[f32], b: usize, yt: &mut [f32]) {
    gemm(&l.weights, l.outputs, l.inputs, xt, b, yt);
    for (row, &bias) in yt.chunks_exact_mut(b.max(1)).zip(&l.bias) {
        for y in row {
            let v = *y + bias;
            *y = if l.relu { v.max(0.0) } else { v };
        }
    }
}

/// `out = in^T` for a row-major `rows x cols` matrix (`out` is resized to `cols x rows`).
fn transpose(m: &[f32], rows: usize, cols: usize, out: &mut Vec<f32>) {
    debug_assert_eq!(m.len(), rows * cols);
    out.clear();
    out.resize(rows * cols, 0.0);
    for (r, row) in m.chunks_exact(cols.max(1)).take(rows).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            out[c * rows + r] = v;
        }
    }
}

impl QNet {
    /// A freshly initialised network: He-uniform (`±sqrt(6 / fan_in)`) for the ReLU trunk,
    /// `±0.1 sqrt(3 / fan_in)` for the head (small initial Q-values), zero biases.
    pub fn new(cfg: &NetConfig, rng: &mut ChaCha8Rng) -> QNet {
        let mut layers = Vec::with_capacity(cfg.hidden.len() + 1);
        let mut width = OBS_LEN;
        for &h in &cfg.hidden {
            let limit = (6.0 / width.max(1) as f32).sqrt();
            layers.push(init_layer(rng, width, h, limit, true));
            width = h;
        }
        let limit = 0.1 * (3.0 / width.max(1) as f32).sqrt();
        layers.push(init_layer(
            rng,
            width,
            head_outputs(cfg.dueling),
            limit,
            false,
        ));
        QNet {
            dueling: cfg.dueling,
            layers,
        }
    }

    /// Whether the head is dueling.
    pub fn dueling(&self) -> bool {
        self.dueling
    }

    /// The layers, trunk first, head last (dueling head: row 0 is `V`, rows `1..` are `A`).
    pub fn layers(&self) -> &[DenseLayer] {
        &self.layers
    }

    /// Q-values of a batch: `x` is `b x OBS_LEN` row-major (already scaled), the result
    /// `b x ACTIONS`. Keeps the activations in `acts` for [`QNet::backward`].
    ///
    /// # Panics
    /// If `x.len() != b * OBS_LEN` (a caller bug, not data).
    pub fn forward<'a>(&self, x: &[f32], b: usize, acts: &'a mut Activations) -> &'a [f32] {
        assert_eq!(
            x.len(),
            b * OBS_LEN,
            "QNet::forward: input is not b x OBS_LEN"
        );
        let nl = self.layers.len();
        acts.b = b;
        // Feature-major inside: every inner loop then runs along the batch.
        transpose(x, b, OBS_LEN, &mut acts.x);
        acts.outs.resize_with(nl, Vec::new);
        for (li, l) in self.layers.iter().enumerate() {
            let (done, rest) = acts.outs.split_at_mut(li);
            let input: &[f32] = if li == 0 { &acts.x } else { &done[li - 1] };
            let out = &mut rest[0];
            out.clear();
            out.resize(b * l.outputs, 0.0);
            dense_forward(l, input, b, out);
        }
        let head = &acts.outs[nl - 1];
        acts.q.clear();
        acts.q.resize(b * ACTIONS, 0.0);
        if self.dueling {
            let (v, adv) = head.split_at(b);
            for (s, q) in acts.q.chunks_exact_mut(ACTIONS).enumerate() {
                let mut sum = 0.0;
                for a in 0..ACTIONS {
                    sum += adv[a * b + s];
                }
                let mean = sum / ACTIONS as f32;
                for (a, q) in q.iter_mut().enumerate() {
                    *q = v[s] + adv[a * b + s] - mean;
                }
            }
        } else {
            transpose(head, ACTIONS, b, &mut acts.q);
        }
        &acts.q
    }

    /// Q-values of one (scaled) observation. Allocates; in a hot loop use [`QNet::forward`]
    /// with `b = 1` and a reused [`Activations`].
    pub fn q_one(&self, x: &[f32; OBS_LEN]) -> [f32; ACTIONS] {
        let mut acts = Activations::default();
        let q = self.forward(x, 1, &mut acts);
        let mut out = [0.0; ACTIONS];
        out.copy_from_slice(q);
        out
    }

    /// Gradients of the loss w.r.t. every parameter, given `dq = dLoss/dQ` (`b x ACTIONS`, for
    /// the batch of the forward pass that filled `acts`). `grads` is overwritten (reshaped and
    /// zeroed first), not accumulated into. The gradient is the plain sum over the batch: put
    /// any `1/b` of a mean loss into `dq`.
    ///
    /// # Panics
    /// If `dq.len() != acts.batch() * ACTIONS` or `acts` came from a net of another shape.
    pub fn backward(&self, acts: &Activations, dq: &[f32], grads: &mut Grads) {
        let b = acts.b;
        assert_eq!(
            dq.len(),
            b * ACTIONS,
            "QNet::backward: dq is not b x ACTIONS"
        );
        assert_eq!(
            acts.outs.len(),
            self.layers.len(),
            "QNet::backward: foreign acts"
        );
        grads.reset(self);
        let Grads {
            layers,
            dy,
            dx,
            wt,
            xr,
        } = grads;
        // dLoss/d(head output), feature-major like everything inside.
        if self.dueling {
            dy.clear();
            dy.resize(b * (ACTIONS + 1), 0.0);
            let (dv, da) = dy.split_at_mut(b);
            for (s, d) in dq.chunks_exact(ACTIONS).enumerate() {
                let sum = d.iter().sum::<f32>();
                let mean = sum / ACTIONS as f32;
                dv[s] = sum;
                for (a, d) in d.iter().enumerate() {
                    da[a * b + s] = d - mean;
                }
            }
        } else {
            transpose(dq, b, ACTIONS, dy);
        }
        for li in (0..self.layers.len()).rev() {
            let l = &self.layers[li];
            let (ni, no) = (l.inputs, l.outputs);
            if l.relu {
                // ReLU' from its output: zero where the unit was off.
                for (g, &h) in dy.iter_mut().zip(&acts.outs[li]) {
                    if h <= 0.0 {
                        *g = 0.0;
                    }
                }
            }
            let input: &[f32] = if li == 0 { &acts.x } else { &acts.outs[li - 1] };
            let g = &mut layers[li];
            for (gb, d) in g.bias.iter_mut().zip(dy.chunks_exact(b.max(1))) {
                *gb = d.iter().sum();
            }
            // dW = dY X^T, with X^T row-major (batch-major) for the kernel.
            transpose(input, ni, b, xr);
            gemm(dy, no, b, xr, ni, &mut g.weights);
            if li > 0 {
                // dX = W^T dY.
                transpose(&l.weights, no, ni, wt);
                dx.clear();
                dx.resize(b * ni, 0.0);
                gemm(wt, ni, no, dy, b, dx);
                std::mem::swap(dy, dx);
            }
        }
    }

    /// Makes this network equal to `other` (the target-network sync), reusing the buffers when
    /// the shapes agree.
    pub fn copy_from(&mut self, other: &QNet) {
        let same =
            self.layers.len() == other.layers.len()
                && self.layers.iter().zip(&other.layers).all(|(a, b)| {
                    a.weights.len() == b.weights.len() && a.bias.len() == b.bias.len()
                });
        if !same {
            *self = other.clone();
            return;
        }
        self.dueling = other.dueling;
        for (a, b) in self.layers.iter_mut().zip(&other.layers) {
            a.inputs = b.inputs;
            a.outputs = b.outputs;
            a.relu = b.relu;
            a.weights.copy_from_slice(&b.weights);
            a.bias.copy_from_slice(&b.bias);
        }
    }

    /// The exchange-format network: dueling folded into a plain last layer, `input_scale`
    /// (what the trainer multiplies raw observations by) folded into the first, so it takes raw
    /// observations. Fails only on a non-finite parameter.
    pub fn to_qnetwork(&self, input_scale: &[f32; OBS_LEN]) -> Result<QNetwork, NetError> {
        let nl = self.layers.len();
        let mut net = if self.dueling {
            let head = &self.layers[nl - 1];
            let ni = head.inputs;
            let value = DenseLayer {
                inputs: ni,
                outputs: 1,
                weights: head.weights[..ni].to_vec(),
                bias: vec![head.bias[0]],
                relu: false,
            };
            let advantage = DenseLayer {
                inputs: ni,
                outputs: ACTIONS,
                weights: head.weights[ni..].to_vec(),
                bias: head.bias[1..].to_vec(),
                relu: false,
            };
            QNetwork::fold_dueling(&self.layers[..nl - 1], &[], &value, &[], &advantage)?
        } else {
            QNetwork {
                layout_version: LAYOUT_VERSION,
                layers: self.layers.clone(),
            }
        };
        net.fold_input_scale(input_scale);
        net.validate()?;
        Ok(net)
    }

    /// Number of trainable parameters.
    pub fn param_count(&self) -> usize {
        self.layers
            .iter()
            .map(|l| l.weights.len() + l.bias.len())
            .sum()
    }
}

/// The Adam optimiser (Kingma & Ba; PyTorch's update form), with optional clipping of the
/// gradient's global L2 norm.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Adam {
    /// Learning rate (> 0; typically 1e-4 .. 1e-3). May be changed between steps.
    pub lr: f32,
    /// First-moment decay (default 0.9).
    pub beta1: f32,
    /// Second-moment decay (default 0.999).
    pub beta2: f32,
    /// Denominator guard (default 1e-8).
    pub eps: f32,
    /// Rescale the gradient to at most this global L2 norm before the update (`None`: off).
    pub clip_norm: Option<f32>,
    /// Steps taken.
    pub t: u64,
    /// First moments.
    m: Grads,
    /// Second moments.
    v: Grads,
    /// Global gradient norm of the last step, before clipping.
    last_norm: f32,
}

impl Adam {
    /// An optimiser for `net` with zero moments.
    pub fn new(net: &QNet, lr: f32, clip_norm: Option<f32>) -> Adam {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            clip_norm,
            t: 0,
            m: Grads::zeros(net),
            v: Grads::zeros(net),
            last_norm: 0.0,
        }
    }

    /// Checks that this optimiser (e.g. loaded from a checkpoint) has moments shaped for `net`,
    /// so [`Adam::step`] will not panic.
    pub fn check(&self, net: &QNet) -> Result<(), NetError> {
        for (what, g) in [("first", &self.m), ("second", &self.v)] {
            if g.layers.len() != net.layers.len() {
                return Err(NetError::Shape {
                    layer: g.layers.len().min(net.layers.len()),
                    why: format!(
                        "Adam {what} moments have {} layers, the net {}",
                        g.layers.len(),
                        net.layers.len()
                    ),
                });
            }
            for (i, (g, l)) in g.layers.iter().zip(&net.layers).enumerate() {
                if g.weights.len() != l.weights.len() || g.bias.len() != l.bias.len() {
                    return Err(NetError::Shape {
                        layer: i,
                        why: format!("Adam {what} moments do not match the layer's shape"),
                    });
                }
            }
        }
        Ok(())
    }

    /// The global gradient norm seen by the last [`Adam::step`], before clipping (for logs).
    pub fn last_grad_norm(&self) -> f32 {
        self.last_norm
    }

    /// One update of `net` along `grads`. A non-finite gradient is not caught here (it makes
    /// the parameters non-finite, which [`QNet::to_qnetwork`] refuses): watch
    /// [`Adam::last_grad_norm`].
    ///
    /// # Panics
    /// If `grads` or the optimiser were shaped for another network (see [`Adam::check`]).
    pub fn step(&mut self, net: &mut QNet, grads: &Grads) {
        assert_eq!(grads.layers.len(), net.layers.len(), "Adam: foreign grads");
        assert_eq!(self.m.layers.len(), net.layers.len(), "Adam: foreign net");
        self.t += 1;
        let norm = grads.norm();
        self.last_norm = norm;
        let scale = match self.clip_norm {
            Some(c) if norm > c => c / norm,
            _ => 1.0,
        };
        let t = self.t as f64;
        let bc1 = 1.0 - (self.beta1 as f64).powf(t);
        let bc2 = 1.0 - (self.beta2 as f64).powf(t);
        let step = (self.lr as f64 / bc1) as f32;
        let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let update = |p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]| {
            assert_eq!(p.len(), g.len(), "Adam: gradient shape");
            assert_eq!(p.len(), m.len(), "Adam: moment shape");
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                let g = g * scale;
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= step * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
            }
        };
        for (((l, g), m), v) in net
            .layers
            .iter_mut()
            .zip(&grads.layers)
            .zip(&mut self.m.layers)
            .zip(&mut self.v.layers)
        {
            update(&mut l.weights, &g.weights, &mut m.weights, &mut v.weights);
            update(&mut l.bias, &g.bias, &mut m.bias, &mut v.bias);
        }
    }
}

/// Huber loss of a residual `x` with threshold `delta` (> 0): `(loss, dloss/dx)`. Quadratic
/// `x^2 / 2` inside `|x| <= delta`, linear `delta (|x| - delta / 2)` outside.
pub fn huber(x: f32, delta: f32) -> (f32, f32) {
    if x.abs() <= delta {
        (0.5 * x * x, x)
    } else {
        (delta * (x.abs() - 0.5 * delta), delta * x.signum())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn rng(seed: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(seed)
    }

    fn random_vec(rng: &mut ChaCha8Rng, n: usize, lim: f32) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-lim..lim)).collect()
    }

    /// Perturbs every parameter (incl. the zero-initialised biases) so tests see a generic net.
    fn jiggle(net: &mut QNet, rng: &mut ChaCha8Rng, amount: f32) {
        for l in &mut net.layers {
            for p in l.weights.iter_mut().chain(l.bias.iter_mut()) {
                *p += rng.random_range(-amount..amount);
            }
        }
    }

    fn loss(net: &QNet, x: &[f32], b: usize, dq: &[f32]) -> f32 {
        let mut acts = Activations::default();
        let q = net.forward(x, b, &mut acts);
        q.iter().zip(dq).map(|(q, d)| q * d).sum()
    }

    fn grad_check(dueling: bool) {
        // GIVEN a tiny generic net, a batch and a random linear loss sum(dq * Q)
        let mut r = rng(11);
        let cfg = NetConfig {
            hidden: vec![6, 5],
            dueling,
        };
        let mut net = QNet::new(&cfg, &mut r);
        jiggle(&mut net, &mut r, 0.3);
        let b = 4;
        let x = random_vec(&mut r, b * OBS_LEN, 1.0);
        let dq = random_vec(&mut r, b * ACTIONS, 1.0);
        // WHEN backward runs
        let mut acts = Activations::default();
        net.forward(&x, b, &mut acts);
        let mut grads = Grads::default();
        net.backward(&acts, &dq, &mut grads);
        // THEN every parameter's gradient matches central differences
        let eps = 1e-3;
        let mut checked = 0;
        for li in 0..net.layers.len() {
            for which in 0..2 {
                let n = if which == 0 {
                    net.layers[li].weights.len()
                } else {
                    net.layers[li].bias.len()
                };
                for k in 0..n {
                    let analytic = if which == 0 {
                        grads.layers[li].weights[k]
                    } else {
                        grads.layers[li].bias[k]
                    };
                    let mut probe = net.clone();
                    let set = |net: &mut QNet, delta: f32| {
                        let l = &mut net.layers[li];
                        let p = if which == 0 {
                            &mut l.weights[k]
                        } else {
                            &mut l.bias[k]
                        };
                        *p += delta;
                    };
                    set(&mut probe, eps);
                    let up = loss(&probe, &x, b, &dq);
                    set(&mut probe, -2.0 * eps);
                    let down = loss(&probe, &x, b, &dq);
                    let numeric = (up - down) / (2.0 * eps);
                    let err = (analytic - numeric).abs();
                    let tol = 1e-2 * analytic.abs().max(numeric.abs()) + 2e-3;
                    assert!(
                        err <= tol,
                        "layer {li} {} {k}: analytic {analytic} numeric {numeric}",
                        if which == 0 { "weight" } else { "bias" }
                    );
                    checked += 1;
                }
            }
        }
        assert_eq!(checked, net.param_count());
        // AND a zero dq gives a zero gradient (grads are overwritten, not accumulated)
        net.backward(&acts, &vec![0.0; b * ACTIONS], &mut grads);
        assert_eq!(grads.norm(), 0.0);
    }

    #[test]
    fn backward_matches_finite_differences_dqn() {
        grad_check(false);
    }

    #[test]
    fn backward_matches_finite_differences_dueling() {
        grad_check(true);
    }

    #[test]
    fn gemm_is_exact_and_path_independent() {
        // GIVEN awkward shapes (tails in rows and columns)
        let mut r = rng(15);
        for (rows, k, cols) in [(9, 64, 96), (64, 11, 37), (5, 96, 64), (1, 3, 1)] {
            let a = random_vec(&mut r, rows * k, 1.0);
            let m = random_vec(&mut r, k * cols, 1.0);
            let mut c = vec![f32::NAN; rows * cols];
            gemm(&a, rows, k, &m, cols, &mut c);
            let mut c8 = vec![f32::NAN; rows * cols];
            gemm_blocked::<8>(&a, rows, k, &m, cols, &mut c8);
            for i in 0..rows {
                for j in 0..cols {
                    // THEN each entry is the in-order sum, bit for bit, on every path
                    let mut want = 0.0f32;
                    for kk in 0..k {
                        want += a[i * k + kk] * m[kk * cols + j];
                    }
                    assert_eq!(
                        c[i * cols + j].to_bits(),
                        want.to_bits(),
                        "{rows}x{k}x{cols}"
                    );
                    assert_eq!(c8[i * cols + j].to_bits(), want.to_bits());
                }
            }
        }
    }

    #[test]
    fn dueling_forward_is_v_plus_centred_a() {
        let mut r = rng(5);
        let mut net = QNet::new(&NetConfig::default(), &mut r);
        jiggle(&mut net, &mut r, 0.1);
        let x: [f32; OBS_LEN] = std::array::from_fn(|_| r.random_range(-1.0..1.0));
        let mut acts = Activations::default();
        let q = net.forward(&x, 1, &mut acts).to_vec();
        let head = &acts.outs[net.layers.len() - 1];
        let mean = head[1..].iter().sum::<f32>() / ACTIONS as f32;
        for a in 0..ACTIONS {
            assert!((q[a] - (head[0] + head[1 + a] - mean)).abs() < 1e-6);
        }
        assert!((q.iter().sum::<f32>() / ACTIONS as f32 - head[0]).abs() < 1e-5);
    }

    #[test]
    fn batched_forward_equals_one_at_a_time() {
        let mut r = rng(6);
        let mut net = QNet::new(&NetConfig::default(), &mut r);
        jiggle(&mut net, &mut r, 0.1);
        let b = 13;
        let x = random_vec(&mut r, b * OBS_LEN, 2.0);
        let mut acts = Activations::default();
        let q = net.forward(&x, b, &mut acts).to_vec();
        for s in 0..b {
            let xs: [f32; OBS_LEN] = x[s * OBS_LEN..(s + 1) * OBS_LEN].try_into().unwrap();
            assert_eq!(net.q_one(&xs)[..], q[s * ACTIONS..(s + 1) * ACTIONS]);
        }
    }

    fn export_check(dueling: bool) {
        // GIVEN a generic trained-looking net and an input scale
        let mut r = rng(7);
        let cfg = NetConfig {
            hidden: vec![64, 64],
            dueling,
        };
        let mut net = QNet::new(&cfg, &mut r);
        jiggle(&mut net, &mut r, 0.1);
        let scale: [f32; OBS_LEN] = std::array::from_fn(|_| r.random_range(0.1..2.0));
        // WHEN exported
        let exported = net.to_qnetwork(&scale).unwrap();
        assert_eq!(exported.layout_version, LAYOUT_VERSION);
        assert_eq!(exported.layers.len(), cfg.hidden.len() + 1);
        // THEN on raw observations it equals the trainer's net on scaled ones
        for _ in 0..50 {
            let raw: [f32; OBS_LEN] = std::array::from_fn(|_| r.random_range(-5.0..5.0));
            let scaled: [f32; OBS_LEN] = std::array::from_fn(|i| raw[i] * scale[i]);
            let (a, b) = (exported.q_values(&raw), net.q_one(&scaled));
            for k in 0..ACTIONS {
                assert!((a[k] - b[k]).abs() < 1e-4, "{k}: {} vs {}", a[k], b[k]);
            }
        }
        // AND a diverged net is refused
        let mut bad = net.clone();
        bad.layers[0].bias[0] = f32::NAN;
        assert!(matches!(bad.to_qnetwork(&scale), Err(NetError::Export(_))));
    }

    #[test]
    fn exported_network_equals_trainer_dqn() {
        export_check(false);
    }

    #[test]
    fn exported_network_equals_trainer_dueling() {
        export_check(true);
    }

    /// Fits Q(s)[a] to a fixed smooth target on 256 samples (full batch, mean squared error);
    /// returns (first loss, last loss, final net).
    fn fit(dueling: bool, steps: usize, clip: Option<f32>) -> (f32, f32, QNet) {
        let mut r = rng(8);
        let cfg = NetConfig {
            hidden: vec![64, 64],
            dueling,
        };
        let mut net = QNet::new(&cfg, &mut r);
        let n = 256;
        let x = random_vec(&mut r, n * OBS_LEN, 1.0);
        let w = random_vec(&mut r, ACTIONS * OBS_LEN, 1.0);
        let target: Vec<f32> = (0..n * ACTIONS)
            .map(|i| {
                let (s, a) = (i / ACTIONS, i % ACTIONS);
                let xs = &x[s * OBS_LEN..(s + 1) * OBS_LEN];
                (dot(&w[a * OBS_LEN..(a + 1) * OBS_LEN], xs)).sin() + 0.5 * xs[a % OBS_LEN]
            })
            .collect();
        let mut adam = Adam::new(&net, 3e-3, clip);
        let (mut acts, mut grads) = (Activations::default(), Grads::default());
        let mut dq = vec![0.0; n * ACTIONS];
        let (mut first, mut last) = (f32::NAN, f32::NAN);
        for step in 0..steps {
            let q = net.forward(&x, n, &mut acts);
            let mut l = 0.0;
            for ((d, q), t) in dq.iter_mut().zip(q).zip(&target) {
                let e = q - t;
                l += 0.5 * e * e / (n * ACTIONS) as f32;
                *d = e / (n * ACTIONS) as f32;
            }
            if step == 0 {
                first = l;
            }
            last = l;
            net.backward(&acts, &dq, &mut grads);
            adam.step(&mut net, &grads);
        }
        (first, last, net)
    }

    #[test]
    fn adam_drives_a_regression_loss_down() {
        for (dueling, clip) in [(false, None), (true, None), (true, Some(1.0))] {
            let (first, last, _) = fit(dueling, 500, clip);
            assert!(
                last < 0.1 * first,
                "dueling {dueling} clip {clip:?}: {first} -> {last}"
            );
        }
    }

    #[test]
    fn training_is_bit_deterministic() {
        let (_, la, a) = fit(true, 20, Some(1.0));
        let (_, lb, b) = fit(true, 20, Some(1.0));
        assert_eq!(la.to_bits(), lb.to_bits());
        assert_eq!(a.layers, b.layers);
    }

    #[test]
    fn clipping_bounds_the_update() {
        // One Adam step moves each parameter by at most ~lr whatever the gradient; with a clip
        // the norm is reported before clipping.
        let mut r = rng(9);
        let mut net = QNet::new(&NetConfig::default(), &mut r);
        let before = net.clone();
        let mut grads = Grads::zeros(&net);
        for l in &mut grads.layers {
            l.weights.iter_mut().for_each(|g| *g = 100.0);
        }
        let mut adam = Adam::new(&net, 1e-3, Some(0.5));
        adam.step(&mut net, &grads);
        assert!(adam.last_grad_norm() > 0.5);
        for (a, b) in net.layers.iter().zip(&before.layers) {
            for (p, q) in a.weights.iter().zip(&b.weights) {
                assert!(((p - q).abs() - 1e-3).abs() < 1e-5);
            }
            assert_eq!(a.bias, b.bias);
        }
    }

    #[test]
    fn huber_values_and_derivatives() {
        let close = |a: (f32, f32), b: (f32, f32)| {
            assert!(
                (a.0 - b.0).abs() < 1e-6 && (a.1 - b.1).abs() < 1e-6,
                "{a:?} vs {b:?}"
            );
        };
        close(huber(0.0, 1.0), (0.0, 0.0));
        close(huber(0.5, 1.0), (0.125, 0.5));
        close(huber(-0.2, 1.0), (0.02, -0.2));
        close(huber(1.0, 1.0), (0.5, 1.0));
        close(huber(3.0, 1.0), (2.5, 1.0));
        close(huber(-3.0, 1.0), (2.5, -1.0));
        close(huber(4.0, 2.0), (6.0, 2.0));
        // continuous at the threshold
        close(huber(1.0 + 1e-6, 1.0), huber(1.0, 1.0));
    }

    #[test]
    fn copy_from_makes_outputs_equal() {
        let mut r = rng(10);
        let a = QNet::new(&NetConfig::default(), &mut r);
        let mut b = QNet::new(&NetConfig::default(), &mut r);
        let x = [0.3f32; OBS_LEN];
        assert_ne!(a.q_one(&x), b.q_one(&x));
        b.copy_from(&a);
        assert_eq!(a.q_one(&x), b.q_one(&x));
        // and across shapes
        let mut c = QNet::new(
            &NetConfig {
                hidden: vec![3],
                dueling: false,
            },
            &mut r,
        );
        c.copy_from(&a);
        assert_eq!(a.q_one(&x), c.q_one(&x));
        assert_eq!(c.param_count(), a.param_count());
    }

    #[test]
    fn serde_round_trip_and_checked_checkpoints() {
        let mut r = rng(12);
        let mut net = QNet::new(&NetConfig::default(), &mut r);
        jiggle(&mut net, &mut r, 0.1);
        let json = serde_json::to_string(&net).unwrap();
        let back: QNet = serde_json::from_str(&json).unwrap();
        let x: [f32; OBS_LEN] = std::array::from_fn(|i| i as f32 * 0.1 - 0.5);
        assert_eq!(net.q_one(&x), back.q_one(&x));
        assert_eq!(net.layers, back.layers);
        // Adam round-trips too (checkpoint resume)
        let adam = Adam::new(&net, 1e-3, Some(10.0));
        let adam2: Adam = serde_json::from_str(&serde_json::to_string(&adam).unwrap()).unwrap();
        assert_eq!(adam2.m.layers, adam.m.layers);
        adam2.check(&net).unwrap();
        let small = QNet::new(
            &NetConfig {
                hidden: vec![3],
                dueling: true,
            },
            &mut r,
        );
        assert!(adam2.check(&small).is_err());
        // A corrupted checkpoint is an error naming the layer, not a panic later
        let mut bad: serde_json::Value = serde_json::from_str(&json).unwrap();
        bad["layers"][1]["weights"].as_array_mut().unwrap().pop();
        let err = serde_json::from_value::<QNet>(bad).unwrap_err().to_string();
        assert!(err.contains("layer 1"), "{err}");
        let mut bad: serde_json::Value = serde_json::from_str(&json).unwrap();
        bad["dueling"] = false.into();
        assert!(serde_json::from_value::<QNet>(bad).is_err());
    }

    #[test]
    fn config_defaults_and_init_scale() {
        let cfg: NetConfig = serde_json::from_str("{}").unwrap();
        assert_eq!(cfg, NetConfig::default());
        assert!(serde_json::from_str::<NetConfig>(r#"{"hiden": [3]}"#).is_err());
        let net = QNet::new(&cfg, &mut rng(13));
        assert_eq!(net.param_count(), 11 * 64 + 64 + 64 * 64 + 64 + 64 * 9 + 9);
        let lim = (6.0f32 / 11.0).sqrt();
        assert!(net.layers[0].weights.iter().all(|w| w.abs() <= lim));
        assert!(
            net.layers[2]
                .weights
                .iter()
                .all(|w| w.abs() <= 0.1 * (3.0f32 / 64.0).sqrt())
        );
        assert!(net.layers.iter().all(|l| l.bias.iter().all(|&b| b == 0.0)));
    }

    /// This thread's CPU time in seconds (Linux), so a loaded machine inflates the figure less.
    fn thread_cpu_s() -> f64 {
        let stat = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
        let after = stat.rsplit(')').next().unwrap_or("");
        let f: Vec<f64> = after
            .split_whitespace()
            .skip(11)
            .take(2)
            .filter_map(|v| v.parse().ok())
            .collect();
        f.iter().sum::<f64>() / 100.0
    }

    /// One double-DQN training update at batch 96 on the default net: three forwards (online on
    /// s, online and target on s'), backward, Adam. Prints the time; run with
    /// `cargo test --release --lib rl::net -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn update_timing() {
        let mut r = rng(14);
        let mut net = QNet::new(&NetConfig::default(), &mut r);
        let mut target = net.clone();
        let b = 96;
        let s = random_vec(&mut r, b * OBS_LEN, 1.0);
        let s2 = random_vec(&mut r, b * OBS_LEN, 1.0);
        let mut adam = Adam::new(&net, 1e-4, Some(10.0));
        let (mut a0, mut a1, mut a2) = (
            Activations::default(),
            Activations::default(),
            Activations::default(),
        );
        let mut grads = Grads::default();
        let mut dq = vec![0.0; b * ACTIONS];
        let mut update = |net: &mut QNet, target: &QNet| {
            let q2 = net.forward(&s2, b, &mut a1);
            let _ = q2[0];
            let t2 = target.forward(&s2, b, &mut a2);
            let _ = t2[0];
            let q = net.forward(&s, b, &mut a0);
            for (i, d) in dq.iter_mut().enumerate() {
                *d = if i % ACTIONS == 0 {
                    huber(q[i] - a2.q[i] - a1.q[i], 1.0).1 / b as f32
                } else {
                    0.0
                };
            }
            net.backward(&a0, &dq, &mut grads);
            adam.step(net, &grads);
        };
        for _ in 0..200 {
            update(&mut net, &target);
        }
        let n = 2000;
        let (w0, c0) = (std::time::Instant::now(), thread_cpu_s());
        for _ in 0..n {
            update(&mut net, &target);
        }
        let per = |t: f64| t * 1e6 / n as f64;
        let (wall, cpu) = (per(w0.elapsed().as_secs_f64()), per(thread_cpu_s() - c0));
        target.copy_from(&net);
        // The parts, one at a time.
        let c0 = thread_cpu_s();
        for _ in 0..n {
            let _ = net.forward(&s, b, &mut a0)[0];
        }
        let fwd = per(thread_cpu_s() - c0);
        let c0 = thread_cpu_s();
        for _ in 0..n {
            net.backward(&a0, &dq, &mut grads);
        }
        let bwd = per(thread_cpu_s() - c0);
        let c0 = thread_cpu_s();
        for _ in 0..n {
            adam.step(&mut net, &grads);
        }
        let step = per(thread_cpu_s() - c0);
        println!(
            "rl::net update (batch {b}, 11-64-64 dueling, 3 forwards + backward + Adam): \
             {wall:.1} us wall, {cpu:.1} us thread CPU; forward {fwd:.1}, backward {bwd:.1}, \
             Adam {step:.1} us CPU"
        );
    }
}
