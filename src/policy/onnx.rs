//! Learned policies as ONNX files: [`export_onnx`] writes a [`QNetwork`] as a plain ONNX MLP
//! with its model card in `metadata_props`, and [`OnnxPolicy`] flies one with tract.
//!
//! The graph is `observation` (float `[N, 11]`, the raw [`Observation::to_array`]) through one
//! `Gemm` (`transB = 1`, so the weights stay in [`DenseLayer`]'s `[out][in]` order) per layer,
//! `Relu` between them, to `q_values` (float `[N, 8]`, higher is better). The trainer has already
//! folded the dueling combine and the input scaling into the layers ([`QNetwork::fold_dueling`],
//! [`QNetwork::fold_input_scale`]), so nothing else is in the graph.
//!
//! A model states the observation/action layout it was trained on in the metadata key
//! [`LAYOUT_KEY`]; [`OnnxPolicy`] refuses a model of another layout, or one that does not say.
//!
//! This is a file-I/O module: [`write_onnx`] and [`OnnxPolicy::load`] touch the file system;
//! everything else is pure.
//!
//! [`DenseLayer`]: super::DenseLayer

use super::dense::DenseKernel;
use super::{
    ACTIONS, Action, DenseLayer, LAYOUT_VERSION, OBS_LEN, Observation, Policy, QNetError, QNetwork,
};
use prost::Message;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tract_onnx::pb;
use tract_onnx::prelude::{
    DatumExt, DatumType, Framework, InferenceModelExt, IntoRunnable, TValue, Tensor, TypedFact,
    TypedSimpleState, tvec,
};

/// Metadata key holding the observation/action layout version ([`LAYOUT_VERSION`]).
pub const LAYOUT_KEY: &str = "relax.layout_version";
/// Prefix of every key [`export_onnx`] writes into `metadata_props`.
pub const META_PREFIX: &str = "relax.";
/// Name of the graph input: float `[N, OBS_LEN]`.
pub const INPUT_NAME: &str = "observation";
/// Name of the graph output: float `[N, ACTIONS]`.
pub const OUTPUT_NAME: &str = "q_values";
/// The ONNX operator set the exporter targets.
pub const OPSET: i64 = 13;
/// The ONNX IR version the exporter writes (IR 7 goes with opset 13).
pub const IR_VERSION: i64 = 7;
/// The `[policy] model` value that names the model built into the binary: `models/d3qn.onnx`
/// as committed (the D3QN that `relax eval` measures), so the default policy needs no file.
pub const BUILTIN_MODEL: &str = "builtin:d3qn";
/// The bytes of [`BUILTIN_MODEL`].
pub static BUILTIN_D3QN: &[u8] = include_bytes!("../../models/d3qn.onnx");

/// Everything that can go wrong writing or loading an ONNX policy. `file` is the path, or
/// `"<bytes>"` for a model given as bytes.
#[derive(Debug, thiserror::Error)]
pub enum OnnxError {
    /// The file could not be read or written.
    #[error("{file}: {what}: {source}")]
    Io {
        /// The file.
        file: String,
        /// What was being done (reading, writing, renaming).
        what: &'static str,
        /// The OS error.
        source: std::io::Error,
    },
    /// The bytes are not an ONNX protobuf with a graph.
    #[error("{file}: not an ONNX model: {why}")]
    NotOnnx {
        /// The file.
        file: String,
        /// What the decoder said.
        why: String,
    },
    /// The graph's input or output is not what a policy needs.
    #[error("{file}: {which} `{name}`: {why}")]
    Shape {
        /// The file.
        file: String,
        /// `"input"` or `"output"`.
        which: &'static str,
        /// The value's name in the graph.
        name: String,
        /// What is wrong, with the found and expected shape or type.
        why: String,
    },
    /// A metadata key a policy needs is absent.
    #[error("{file}: metadata key `{key}` is missing (expected {expected})")]
    MissingMeta {
        /// The file.
        file: String,
        /// The key.
        key: String,
        /// What it should hold.
        expected: String,
    },
    /// A metadata key holds a value this build does not accept.
    #[error("{file}: metadata key `{key}` is `{found}`, expected {expected}")]
    BadMeta {
        /// The file.
        file: String,
        /// The key.
        key: String,
        /// The value in the model.
        found: String,
        /// What this build accepts.
        expected: String,
    },
    /// The network to export is malformed.
    #[error("cannot export: {0}")]
    Network(#[from] QNetError),
    /// tract refused or failed to run the model.
    #[error("{file}: tract: {why}")]
    Tract {
        /// The file.
        file: String,
        /// tract's error chain as text.
        why: String,
    },
}

/// The model card's machine-readable part, stored in the ONNX `metadata_props` as
/// `relax.<field>` (and `relax.extra.<key>` for [`ModelMeta::extra`]). Written by the trainer;
/// empty fields are left out of the file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelMeta {
    /// Training algorithm, `"d3qn"` or `"dqn"` (free text; used in [`OnnxPolicy`]'s name).
    pub algorithm: String,
    /// The command line that trained the model.
    pub command: String,
    /// The trainer's random seed.
    pub seed: Option<u64>,
    /// Wall-clock training time, seconds (>= 0).
    pub train_seconds: Option<f64>,
    /// Environment steps trained (>= 0).
    pub train_steps: Option<u64>,
    /// Episodes trained (>= 0).
    pub episodes: Option<u64>,
    /// Source revision of the trainer (`git describe` or a commit hash).
    pub git_revision: String,
    /// When training finished, as text the trainer chose (e.g. RFC 3339 UTC).
    pub created: String,
    /// Anything else the model card wants machine-readable (key without the prefix).
    pub extra: BTreeMap<String, String>,
}

impl ModelMeta {
    /// The `metadata_props` entries for this card (without [`LAYOUT_KEY`]), keys sorted.
    pub fn to_props(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        let mut put = |k: &str, v: String| {
            if !v.is_empty() {
                m.insert(format!("{META_PREFIX}{k}"), v);
            }
        };
        let opt = |v: Option<String>| v.unwrap_or_default();
        put("algorithm", self.algorithm.clone());
        put("command", self.command.clone());
        put("seed", opt(self.seed.map(|v| v.to_string())));
        put(
            "train_seconds",
            opt(self.train_seconds.map(|v| v.to_string())),
        );
        put("train_steps", opt(self.train_steps.map(|v| v.to_string())));
        put("episodes", opt(self.episodes.map(|v| v.to_string())));
        put("git_revision", self.git_revision.clone());
        put("created", self.created.clone());
        for (k, v) in &self.extra {
            put(&format!("extra.{k}"), v.clone());
        }
        m
    }

    /// Reads a card back from `metadata_props` entries; `file` names the model in errors.
    /// Keys outside [`META_PREFIX`] and [`LAYOUT_KEY`] are ignored; a number that does not
    /// parse is [`OnnxError::BadMeta`].
    pub fn from_props(props: &BTreeMap<String, String>, file: &str) -> Result<Self, OnnxError> {
        fn num<T: std::str::FromStr>(
            props: &BTreeMap<String, String>,
            file: &str,
            k: &str,
            expected: &str,
        ) -> Result<Option<T>, OnnxError> {
            let key = format!("{META_PREFIX}{k}");
            match props.get(&key) {
                None => Ok(None),
                Some(v) => v.parse().map(Some).map_err(|_| OnnxError::BadMeta {
                    file: file.into(),
                    key,
                    found: v.clone(),
                    expected: expected.into(),
                }),
            }
        }
        let text = |k: &str| {
            props
                .get(&format!("{META_PREFIX}{k}"))
                .cloned()
                .unwrap_or_default()
        };
        let extra_prefix = format!("{META_PREFIX}extra.");
        Ok(ModelMeta {
            algorithm: text("algorithm"),
            command: text("command"),
            seed: num(props, file, "seed", "an unsigned integer")?,
            train_seconds: num(props, file, "train_seconds", "a number of seconds")?,
            train_steps: num(props, file, "train_steps", "an unsigned integer")?,
            episodes: num(props, file, "episodes", "an unsigned integer")?,
            git_revision: text("git_revision"),
            created: text("created"),
            extra: props
                .iter()
                .filter_map(|(k, v)| Some((k.strip_prefix(&extra_prefix)?.to_string(), v.clone())))
                .collect(),
        })
    }
}

/// How [`export_onnx_with`] writes a dense layer.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DenseOp {
    /// One `Gemm` node (`transB = 1`) per layer: the default, as fast as the other in tract.
    #[default]
    Gemm,
    /// `MatMul` by the transposed weights, then `Add` of the bias.
    MatMulAdd,
}

/// Builds the ONNX model of `net` with `meta` as its card, as protobuf bytes (see the module
/// docs for the graph). The network is validated first.
pub fn export_onnx(net: &QNetwork, meta: &ModelMeta) -> Result<Vec<u8>, OnnxError> {
    export_onnx_with(net, meta, DenseOp::default())
}

/// [`export_onnx`] with a choice of dense-layer operator (for benchmarks and interop).
pub fn export_onnx_with(
    net: &QNetwork,
    meta: &ModelMeta,
    op: DenseOp,
) -> Result<Vec<u8>, OnnxError> {
    Ok(model_proto(net, meta, op)?.encode_to_vec())
}

/// [`export_onnx`] written to `path` through a temporary file in the same directory and a
/// rename, so a reader never sees half a model.
pub fn write_onnx(path: &Path, net: &QNetwork, meta: &ModelMeta) -> Result<(), OnnxError> {
    let bytes = export_onnx(net, meta)?;
    let file = path.display().to_string();
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    let io = |what, source| OnnxError::Io {
        file: file.clone(),
        what,
        source,
    };
    std::fs::write(&tmp, &bytes).map_err(|e| io("writing the temporary file", e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io("renaming the temporary file", e)
    })
}

fn value_info(
    name: &str,
    dims: [pb::tensor_shape_proto::dimension::Value; 2],
) -> pb::ValueInfoProto {
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: pb::tensor_proto::DataType::Float as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: dims
                        .into_iter()
                        .map(|v| pb::tensor_shape_proto::Dimension {
                            value: Some(v),
                            ..Default::default()
                        })
                        .collect(),
                }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

fn float_tensor(name: String, dims: Vec<i64>, data: Vec<f32>) -> pb::TensorProto {
    pb::TensorProto {
        name,
        dims,
        data_type: pb::tensor_proto::DataType::Float as i32,
        float_data: data,
        ..Default::default()
    }
}

fn node(op: &str, name: String, input: Vec<String>, output: String) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.into(),
        name,
        input,
        output: vec![output],
        ..Default::default()
    }
}

fn model_proto(net: &QNetwork, meta: &ModelMeta, op: DenseOp) -> Result<pb::ModelProto, OnnxError> {
    use pb::tensor_shape_proto::dimension::Value::{DimParam, DimValue};
    net.validate()?;
    let mut g = pb::GraphProto {
        name: "relax_qnet".into(),
        input: vec![value_info(
            INPUT_NAME,
            [DimParam("N".into()), DimValue(OBS_LEN as i64)],
        )],
        output: vec![value_info(
            OUTPUT_NAME,
            [DimParam("N".into()), DimValue(ACTIONS as i64)],
        )],
        ..Default::default()
    };
    let last = net.layers.len() - 1;
    let mut x = INPUT_NAME.to_string();
    for (i, l) in net.layers.iter().enumerate() {
        let (w, b) = (format!("l{i}.weight"), format!("l{i}.bias"));
        let (o, n) = (l.outputs as i64, l.inputs as i64);
        let affine = if i == last && !l.relu {
            OUTPUT_NAME.to_string()
        } else {
            format!("l{i}.affine")
        };
        g.initializer
            .push(float_tensor(b.clone(), vec![o], l.bias.clone()));
        match op {
            DenseOp::Gemm => {
                g.initializer
                    .push(float_tensor(w.clone(), vec![o, n], l.weights.clone()));
                let mut gemm = node("Gemm", format!("l{i}.gemm"), vec![x, w, b], affine.clone());
                gemm.attribute.push(pb::AttributeProto {
                    name: "transB".into(),
                    r#type: pb::attribute_proto::AttributeType::Int as i32,
                    i: 1,
                    ..Default::default()
                });
                g.node.push(gemm);
            }
            DenseOp::MatMulAdd => {
                // MatMul wants [in][out]: transpose here rather than in the graph.
                let mut wt = vec![0.0; l.weights.len()];
                for r in 0..l.outputs {
                    for c in 0..l.inputs {
                        wt[c * l.outputs + r] = l.weights[r * l.inputs + c];
                    }
                }
                g.initializer.push(float_tensor(w.clone(), vec![n, o], wt));
                let mm = format!("l{i}.matmul");
                g.node
                    .push(node("MatMul", mm.clone(), vec![x, w], mm.clone()));
                g.node.push(node(
                    "Add",
                    format!("l{i}.add"),
                    vec![mm, b],
                    affine.clone(),
                ));
            }
        }
        x = affine;
        if l.relu {
            let y = if i == last {
                OUTPUT_NAME.to_string()
            } else {
                format!("l{i}.relu")
            };
            g.node
                .push(node("Relu", format!("l{i}.relu"), vec![x], y.clone()));
            x = y;
        }
    }
    let mut props = meta.to_props();
    props.insert(LAYOUT_KEY.into(), net.layout_version.to_string());
    Ok(pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "relax".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        doc_string: format!(
            "relax Q-network: {INPUT_NAME} [N,{OBS_LEN}] -> {OUTPUT_NAME} [N,{ACTIONS}], \
             observation/action layout {}",
            net.layout_version
        ),
        graph: Some(g),
        metadata_props: props
            .into_iter()
            .map(|(key, value)| pb::StringStringEntryProto { key, value })
            .collect(),
        ..Default::default()
    })
}

/// How [`OnnxPolicy`] evaluates its network.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OnnxEngine {
    /// The [`DenseKernel`] when the graph reads as a dense/ReLU chain and the kernel's answers
    /// match tract's on [`PROBES`] inputs; tract otherwise.
    #[default]
    Auto,
    /// tract for every decision.
    Tract,
}

impl std::str::FromStr for OnnxEngine {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(OnnxEngine::Auto),
            "tract" => Ok(OnnxEngine::Tract),
            other => Err(format!(
                "onnx engine {other:?} is not known (known: \"auto\", \"tract\")"
            )),
        }
    }
}

/// Probe observations on which the [`DenseKernel`] must agree with tract before it flies.
pub const PROBES: usize = 64;

/// Largest difference allowed between the kernel's and tract's Q-values, relative to the
/// observation's largest `|q|` (at least 1): a Q-value near 0 is often a difference of large
/// terms, whose rounding follows their size, not its own.
pub const PROBE_TOLERANCE: f32 = 1e-5;

/// A float initializer's dims and values (`float_data` or little-endian `raw_data`).
fn initializer<'a>(
    inits: &'a BTreeMap<&str, &pb::TensorProto>,
    name: &str,
) -> Option<(&'a [i64], Vec<f32>)> {
    let t = inits.get(name)?;
    if t.data_type != pb::tensor_proto::DataType::Float as i32 {
        return None;
    }
    let data = if !t.float_data.is_empty() {
        t.float_data.clone()
    } else {
        if t.raw_data.len() % 4 != 0 {
            return None;
        }
        t.raw_data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let n: i64 = t.dims.iter().product();
    (usize::try_from(n).ok()? == data.len()).then_some((&t.dims[..], data))
}

/// Reads `graph` as a chain `input -> (Gemm | MatMul [+ Add]) [-> Relu] ... -> output` with
/// constant weights, as [`export_onnx_with`] writes it either way; `None` for anything else
/// (another operator, an attribute other than `transB`, a branch), which tract then runs.
fn dense_chain(graph: &pb::GraphProto) -> Option<QNetwork> {
    let inits: BTreeMap<&str, &pb::TensorProto> = graph
        .initializer
        .iter()
        .map(|t| (t.name.as_str(), t))
        .collect();
    let [output] = &graph.output[..] else {
        return None;
    };
    let mut cur = graph
        .input
        .iter()
        .find(|i| !inits.contains_key(i.name.as_str()))?
        .name
        .clone();
    let mut layers: Vec<DenseLayer> = Vec::new();
    // A MatMul's layer waits for its Add.
    let mut bias_pending = false;
    for n in &graph.node {
        let [out] = &n.output[..] else {
            return None;
        };
        if n.input.first() != Some(&cur) {
            return None;
        }
        match (n.op_type.as_str(), &n.input[..]) {
            ("Gemm", [_, w, rest @ ..]) if !bias_pending && rest.len() <= 1 => {
                let mut trans_b = false;
                for a in &n.attribute {
                    match a.name.as_str() {
                        "transB" => trans_b = a.i == 1,
                        "transA" if a.i == 0 => {}
                        "alpha" | "beta" if a.f == 1.0 => {}
                        _ => return None,
                    }
                }
                let (dims, data) = initializer(&inits, w)?;
                let &[r, c] = dims else { return None };
                let (outputs, inputs) = if trans_b { (r, c) } else { (c, r) };
                let (outputs, inputs) = (
                    usize::try_from(outputs).ok()?,
                    usize::try_from(inputs).ok()?,
                );
                let weights = if trans_b {
                    data
                } else {
                    transpose(&data, inputs, outputs)
                };
                let bias = match rest {
                    [b] => bias_of(&inits, b, outputs)?,
                    _ => vec![0.0; outputs],
                };
                layers.push(DenseLayer {
                    inputs,
                    outputs,
                    weights,
                    bias,
                    relu: false,
                });
            }
            ("MatMul", [_, w]) if !bias_pending => {
                let (dims, data) = initializer(&inits, w)?;
                let &[inputs, outputs] = dims else {
                    return None;
                };
                let (inputs, outputs) = (
                    usize::try_from(inputs).ok()?,
                    usize::try_from(outputs).ok()?,
                );
                let weights = transpose(&data, inputs, outputs);
                layers.push(DenseLayer {
                    inputs,
                    outputs,
                    weights,
                    bias: vec![0.0; outputs],
                    relu: false,
                });
                bias_pending = true;
            }
            ("Add", [_, b]) if bias_pending => {
                let l = layers.last_mut()?;
                l.bias = bias_of(&inits, b, l.outputs)?;
                bias_pending = false;
            }
            ("Relu", [_]) => {
                let l = layers.last_mut()?;
                if l.relu {
                    return None;
                }
                l.relu = true;
                bias_pending = false;
            }
            _ => return None,
        }
        cur = out.clone();
    }
    let net = QNetwork {
        layout_version: LAYOUT_VERSION,
        layers,
    };
    (cur == output.name && net.validate().is_ok()).then_some(net)
}

/// A `[r][c]` matrix as `[c][r]`.
fn transpose(m: &[f32], r: usize, c: usize) -> Vec<f32> {
    let mut t = vec![0.0; m.len()];
    for i in 0..r {
        for j in 0..c {
            t[j * r + i] = m[i * c + j];
        }
    }
    t
}

/// A bias initializer of shape `[n]` or `[1, n]`.
fn bias_of(inits: &BTreeMap<&str, &pb::TensorProto>, name: &str, n: usize) -> Option<Vec<f32>> {
    let (dims, data) = initializer(inits, name)?;
    (matches!(dims, [d] | [1, d] if usize::try_from(*d).ok() == Some(n))).then_some(data)
}

/// The probe observations: all zeros, then seeded draws over the ranges a flight sees.
fn probe_observations() -> Vec<[f32; OBS_LEN]> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5eed);
    let mut v = vec![[0.0; OBS_LEN]];
    while v.len() < PROBES {
        let mut o = [0.0f32; OBS_LEN];
        for (i, x) in o.iter_mut().enumerate() {
            *x = match i {
                0 | 1 => rng.random_range(-40.0..40.0),
                2 => rng.random_range(-3.0..3.0),
                _ => rng.random_range(0.0..12.0),
            };
        }
        v.push(o);
    }
    v
}

/// A learned policy from an ONNX file: the Q-network runs once per decision, batch 1.
///
/// tract loads, checks and can run every model. The runnable plan, its state and the input
/// tensor are built once in [`OnnxPolicy::load`] and reused, so a tract decision allocates only
/// tract's intermediate activations. With [`OnnxEngine::Auto`] a graph that is a plain
/// dense/ReLU chain (every relax model) is flown by the [`DenseKernel`] instead, once its
/// Q-values matched tract's within [`PROBE_TOLERANCE`] on [`PROBES`] inputs: tract's per-node
/// overhead is most of its time on a network this small.
pub struct OnnxPolicy {
    name: String,
    file: String,
    meta: ModelMeta,
    /// The fast path, when the graph allowed it and it matched tract.
    kernel: Option<DenseKernel>,
    state: TypedSimpleState,
    /// The `[1, OBS_LEN]` input, written in place when tract holds no other reference to it.
    input: Arc<Tensor>,
    failures: u64,
}

impl std::fmt::Debug for OnnxPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OnnxPolicy")
            .field("name", &self.name)
            .field("file", &self.file)
            .field("meta", &self.meta)
            .field("engine", &self.engine())
            .field("failures", &self.failures)
            .finish_non_exhaustive()
    }
}

impl OnnxPolicy {
    /// Reads, checks and prepares the model at `path` (see [`OnnxPolicy::from_bytes`]), with
    /// [`OnnxEngine::Auto`].
    pub fn load(path: &Path) -> Result<OnnxPolicy, OnnxError> {
        Self::load_with(path, OnnxEngine::Auto)
    }

    /// [`OnnxPolicy::load`] with a choice of engine.
    pub fn load_with(path: &Path, engine: OnnxEngine) -> Result<OnnxPolicy, OnnxError> {
        let file = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| OnnxError::Io {
            file: file.clone(),
            what: "reading the model",
            source,
        })?;
        Self::from_bytes_with(&bytes, &file, engine)
    }

    /// Checks and prepares a model given as bytes: an ONNX graph with one float input
    /// `[N or 1, OBS_LEN]` and one float output `[.., ACTIONS]`, and [`LAYOUT_KEY`] equal to
    /// [`LAYOUT_VERSION`]. Errors name the model `"<bytes>"`.
    pub fn from_bytes(bytes: &[u8]) -> Result<OnnxPolicy, OnnxError> {
        Self::from_bytes_named(bytes, "<bytes>")
    }

    /// [`OnnxPolicy::from_bytes`] with `file` naming the model in errors.
    pub fn from_bytes_named(bytes: &[u8], file: &str) -> Result<OnnxPolicy, OnnxError> {
        Self::from_bytes_with(bytes, file, OnnxEngine::Auto)
    }

    /// [`OnnxPolicy::from_bytes_named`] with a choice of engine.
    pub fn from_bytes_with(
        bytes: &[u8],
        file: &str,
        engine: OnnxEngine,
    ) -> Result<OnnxPolicy, OnnxError> {
        let proto = pb::ModelProto::decode(bytes).map_err(|e| OnnxError::NotOnnx {
            file: file.into(),
            why: e.to_string(),
        })?;
        let Some(graph) = proto.graph.as_ref() else {
            return Err(OnnxError::NotOnnx {
                file: file.into(),
                why: "the protobuf holds no graph".into(),
            });
        };
        let props: BTreeMap<String, String> = proto
            .metadata_props
            .iter()
            .map(|e| (e.key.clone(), e.value.clone()))
            .collect();
        let expected_layout = format!("{LAYOUT_VERSION} (this build's observation/action layout)");
        match props.get(LAYOUT_KEY) {
            None => {
                return Err(OnnxError::MissingMeta {
                    file: file.into(),
                    key: LAYOUT_KEY.into(),
                    expected: expected_layout,
                });
            }
            Some(v) if v.trim().parse::<u32>().ok() != Some(LAYOUT_VERSION) => {
                return Err(OnnxError::BadMeta {
                    file: file.into(),
                    key: LAYOUT_KEY.into(),
                    found: v.clone(),
                    expected: expected_layout,
                });
            }
            Some(_) => {}
        }
        let meta = ModelMeta::from_props(&props, file)?;
        check_io(graph, file)?;

        let tract = |e: tract_onnx::prelude::TractError| OnnxError::Tract {
            file: file.into(),
            why: format!("{e:#}"),
        };
        // Batch fixed to 1: no symbol to resolve per call.
        let model = tract_onnx::onnx()
            .model_for_proto_model(&proto)
            .map_err(tract)?
            .with_input_fact(0, f32::fact([1, OBS_LEN]).into())
            .map_err(tract)?
            .into_optimized()
            .map_err(tract)?;
        let out: &TypedFact = model.output_fact(0).map_err(tract)?;
        if out.datum_type != DatumType::F32 || out.shape.as_concrete() != Some(&[1, ACTIONS][..]) {
            return Err(OnnxError::Shape {
                file: file.into(),
                which: "output",
                name: graph.output[0].name.clone(),
                why: format!(
                    "computes {:?} {:?} for one observation, expected f32 [1, {ACTIONS}]",
                    out.datum_type, out.shape
                ),
            });
        }
        let plan = model.into_runnable().map_err(tract)?;
        let state = TypedSimpleState::new(&plan).map_err(tract)?;
        let input = Arc::new(Tensor::zero::<f32>(&[1, OBS_LEN]).map_err(tract)?);
        let algorithm = if meta.algorithm.is_empty() {
            "unknown"
        } else {
            &meta.algorithm
        };
        let mut policy = OnnxPolicy {
            name: format!("onnx:{algorithm}"),
            file: file.into(),
            meta,
            kernel: None,
            state,
            input,
            failures: 0,
        };
        // One trial run, so a model that cannot run fails here and not in flight.
        policy.tract_q_values(&[0.0; OBS_LEN])?;
        if engine == OnnxEngine::Auto {
            policy.kernel = policy.checked_kernel(graph)?;
        }
        Ok(policy)
    }

    /// The [`DenseKernel`] for `graph` if it reads as a dense chain and agrees with tract on
    /// every probe; a disagreement is logged and leaves tract in charge.
    fn checked_kernel(&mut self, graph: &pb::GraphProto) -> Result<Option<DenseKernel>, OnnxError> {
        // The caller checked the model's layout key against this build's.
        let Some(net) = dense_chain(graph) else {
            tracing::info!(file = %self.file, "onnx policy: graph is not a plain dense chain, tract runs it");
            return Ok(None);
        };
        let Ok(mut kernel) = DenseKernel::new(&net) else {
            return Ok(None);
        };
        let mut worst = 0.0f32;
        for obs in probe_observations() {
            let (t, k) = (self.tract_q_values(&obs)?, kernel.q_values(&obs));
            let scale = t.iter().fold(1.0f32, |m, q| m.max(q.abs()));
            for (a, b) in t.iter().zip(&k) {
                let d = (a - b).abs() / scale;
                // NaN differences count as failures.
                worst = if d.is_nan() {
                    f32::INFINITY
                } else {
                    worst.max(d)
                };
            }
        }
        if worst <= PROBE_TOLERANCE {
            Ok(Some(kernel))
        } else {
            tracing::warn!(
                file = %self.file,
                worst,
                "onnx policy: the dense kernel disagrees with tract, tract runs the model"
            );
            Ok(None)
        }
    }

    /// Which engine flies the decisions: `"dense"` ([`DenseKernel`], checked against tract) or
    /// `"tract"`.
    pub fn engine(&self) -> &'static str {
        if self.kernel.is_some() {
            "dense"
        } else {
            "tract"
        }
    }

    /// The model card read from the file.
    pub fn meta(&self) -> &ModelMeta {
        &self.meta
    }

    /// The file the model came from (`"<bytes>"` for [`OnnxPolicy::from_bytes`]).
    pub fn file(&self) -> &str {
        &self.file
    }

    /// How many decisions failed in tract (each answered with all-zero preferences).
    pub fn failures(&self) -> u64 {
        self.failures
    }

    /// The network's Q-values for one raw observation (`[x_d, y_d, z_d, d_0..d_7]`), from the
    /// engine in charge ([`OnnxPolicy::engine`]).
    pub fn q_values(&mut self, obs: &[f32; OBS_LEN]) -> Result<[f32; ACTIONS], OnnxError> {
        match &mut self.kernel {
            Some(k) => Ok(k.q_values(obs)),
            None => self.tract_q_values(obs),
        }
    }

    /// The network's Q-values computed by tract, whichever engine is in charge.
    pub fn tract_q_values(&mut self, obs: &[f32; OBS_LEN]) -> Result<[f32; ACTIONS], OnnxError> {
        let tract = |e: tract_onnx::prelude::TractError| OnnxError::Tract {
            file: self.file.clone(),
            why: format!("{e:#}"),
        };
        // tract dropped its reference at the end of the last run, so this is normally in place.
        if Arc::get_mut(&mut self.input).is_none() {
            self.input = Arc::new(Tensor::zero::<f32>(&[1, OBS_LEN]).map_err(tract)?);
        }
        // Unique: either tract let go of it or it was just created above.
        let input = Arc::get_mut(&mut self.input).expect("input Arc is unique");
        input
            .try_as_plain_ram_mut()
            .and_then(|mut v| {
                v.as_slice_mut::<f32>()?.copy_from_slice(obs);
                Ok(())
            })
            .map_err(tract)?;
        let out = self
            .state
            .run(tvec!(TValue::from_const(self.input.clone())))
            .map_err(tract)?;
        let mut q = [0.0; ACTIONS];
        let view = out[0].try_as_plain_ram().map_err(tract)?;
        let s = view.as_slice::<f32>().map_err(tract)?;
        if s.len() != ACTIONS {
            return Err(OnnxError::Tract {
                file: self.file.clone(),
                why: format!("returned {} values, expected {ACTIONS}", s.len()),
            });
        }
        q.copy_from_slice(s);
        Ok(q)
    }
}

/// The index of the largest value; ties go to the lowest index, NaN never wins (all NaN: 0).
pub fn argmax(q: &[f32; ACTIONS]) -> usize {
    let mut best = 0;
    for (k, &v) in q.iter().enumerate().skip(1) {
        if v > q[best] || (q[best].is_nan() && !v.is_nan()) {
            best = k;
        }
    }
    best
}

impl Policy for OnnxPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn act(&mut self, obs: &Observation) -> Action {
        let q = self.preferences(obs);
        // argmax is below ACTIONS by construction.
        Action::new(argmax(&q)).expect("argmax < ACTIONS")
    }

    fn has_q_values(&self) -> bool {
        true
    }

    fn preferences(&mut self, obs: &Observation) -> [f32; ACTIONS] {
        match self.q_values(&obs.to_array()) {
            Ok(q) => q,
            Err(e) => {
                self.failures += 1;
                tracing::error!(failures = self.failures, "onnx policy: {e}");
                [0.0; ACTIONS]
            }
        }
    }
}

/// Checks the graph's single input and output against what a policy feeds and reads.
fn check_io(graph: &pb::GraphProto, file: &str) -> Result<(), OnnxError> {
    use pb::tensor_shape_proto::dimension::Value;
    let inits: std::collections::HashSet<&str> =
        graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|i| !inits.contains(i.name.as_str()))
        .collect();
    let err = |which, name: &str, why: String| OnnxError::Shape {
        file: file.into(),
        which,
        name: name.into(),
        why,
    };
    if inputs.len() != 1 {
        return Err(err(
            "input",
            &inputs
                .iter()
                .map(|i| i.name.as_str())
                .collect::<Vec<_>>()
                .join(","),
            format!("the graph has {} inputs, expected 1", inputs.len()),
        ));
    }
    if graph.output.len() != 1 {
        return Err(err(
            "output",
            &graph
                .output
                .iter()
                .map(|o| o.name.as_str())
                .collect::<Vec<_>>()
                .join(","),
            format!("the graph has {} outputs, expected 1", graph.output.len()),
        ));
    }
    // tract looks the output up by name among the values the graph computes and panics when
    // none has it.
    let out = graph.output[0].name.as_str();
    let computed = graph.node.iter().flat_map(|n| &n.output).any(|o| o == out)
        || graph.input.iter().any(|i| i.name == out)
        || inits.contains(out);
    if !computed {
        return Err(err(
            "output",
            out,
            "no node of the graph computes it".into(),
        ));
    }
    // Each value as (elem_type, dims), a dim as Some(n) or None for a symbol.
    let describe = |v: &pb::ValueInfoProto| -> Option<(i32, Vec<Option<i64>>)> {
        let Some(pb::type_proto::Value::TensorType(t)) = v.r#type.as_ref()?.value.as_ref() else {
            return None;
        };
        let dims = t
            .shape
            .as_ref()?
            .dim
            .iter()
            .map(|d| match &d.value {
                Some(Value::DimValue(n)) => Some(*n),
                _ => None,
            })
            .collect();
        Some((t.elem_type, dims))
    };
    let show = |dims: &[Option<i64>]| {
        let d: Vec<String> = dims
            .iter()
            .map(|d| d.map_or("?".into(), |n| n.to_string()))
            .collect();
        format!("[{}]", d.join(", "))
    };
    let float = pb::tensor_proto::DataType::Float as i32;
    for (which, v, width) in [
        ("input", inputs[0], OBS_LEN as i64),
        ("output", &graph.output[0], ACTIONS as i64),
    ] {
        let Some((ty, dims)) = describe(v) else {
            return Err(err(which, &v.name, "declares no tensor shape".into()));
        };
        let expected = format!("expected float [N or 1, {width}]");
        if ty != float {
            return Err(err(
                which,
                &v.name,
                format!("element type {ty}, {expected}"),
            ));
        }
        let batch_ok = which == "output" || matches!(dims.first(), Some(None | Some(1)));
        if dims.len() != 2 || dims[1] != Some(width) || !batch_ok {
            return Err(err(
                which,
                &v.name,
                format!("shape {}, {expected}", show(&dims)),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::policy::DenseLayer;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn layer(rng: &mut ChaCha8Rng, inputs: usize, outputs: usize, relu: bool) -> DenseLayer {
        DenseLayer::random(rng, inputs, outputs, relu, (0.5, 0.5))
    }

    /// A folded-style 11-h-h-8 network, as the trainer hands over.
    fn net(seed: u64, hidden: usize) -> QNetwork {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        QNetwork {
            layout_version: LAYOUT_VERSION,
            layers: vec![
                layer(&mut rng, OBS_LEN, hidden, true),
                layer(&mut rng, hidden, hidden, true),
                layer(&mut rng, hidden, ACTIONS, false),
            ],
        }
    }

    #[test]
    fn an_output_that_no_node_computes_is_an_error_not_a_panic() {
        // Found by fuzzing (fuzz/README.md): tract panicked looking the output up by name.
        let mut proto = model_proto(&net(5, 4), &meta(), DenseOp::Gemm).unwrap();
        proto.graph.as_mut().unwrap().output[0].name = "q_nowhere".into();
        let e = OnnxPolicy::from_bytes_named(&proto.encode_to_vec(), "m.onnx")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("m.onnx: output `q_nowhere`") && e.contains("no node"),
            "{e}"
        );
    }

    fn meta() -> ModelMeta {
        ModelMeta {
            algorithm: "d3qn".into(),
            command: "relax train --seed 7".into(),
            seed: Some(7),
            train_seconds: Some(12.5),
            train_steps: Some(40_000),
            extra: BTreeMap::from([("reward".into(), "paper-eq7".into())]),
            ..Default::default()
        }
    }

    fn random_obs(rng: &mut ChaCha8Rng) -> [f32; OBS_LEN] {
        std::array::from_fn(|i| {
            if i < 3 {
                rng.random_range(-20.0..20.0)
            } else {
                rng.random_range(0.0..12.0)
            }
        })
    }

    #[test]
    fn round_trip_matches_pure_rust_q_values() {
        // GIVEN a seeded 11-64-64-8 network exported both ways
        let n = net(11, 64);
        for op in [DenseOp::Gemm, DenseOp::MatMulAdd] {
            let bytes = export_onnx_with(&n, &meta(), op).unwrap();
            let mut p = OnnxPolicy::from_bytes(&bytes).unwrap();
            assert_eq!(p.name(), "onnx:d3qn");
            assert_eq!(p.meta(), &meta());
            // (either form reads as a dense chain, so the kernel flies it)
            assert_eq!(p.engine(), "dense", "{op:?}");
            // WHEN tract, the flying engine and the trainer's network evaluate 100 observations
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            for _ in 0..100 {
                let x = random_obs(&mut rng);
                let want = n.q_values(&x);
                let tract = p.tract_q_values(&x).unwrap();
                let got = p.preferences(&Observation::from_array(x));
                // THEN the Q-values agree to float rounding (1e-5 relative: |Q| reaches ~50
                // here and tract sums in another order) and act is their argmax
                for k in 0..ACTIONS {
                    let tol = 1e-5 * want[k].abs().max(1.0);
                    for (engine, q) in [("tract", tract), ("flying", got)] {
                        assert!(
                            (q[k] - want[k]).abs() <= tol,
                            "{op:?} {engine} {k}: {q:?} vs {want:?}"
                        );
                    }
                }
                assert_eq!(p.act(&Observation::from_array(x)).index(), argmax(&want));
            }
            assert_eq!(p.failures(), 0);
        }
    }

    #[test]
    fn tract_flies_when_asked_or_when_the_graph_is_not_a_plain_chain() {
        let n = net(3, 16);
        let bytes = export_onnx(&n, &meta()).unwrap();
        let p = OnnxPolicy::from_bytes_with(&bytes, "m.onnx", OnnxEngine::Tract).unwrap();
        assert_eq!(p.engine(), "tract");
        assert_eq!("tract".parse::<OnnxEngine>(), Ok(OnnxEngine::Tract));
        assert!(
            "fast"
                .parse::<OnnxEngine>()
                .unwrap_err()
                .contains("\"fast\"")
        );
        // A Gemm with alpha = 2 is still valid ONNX, but not the chain the kernel computes.
        let mut proto = model_proto(&n, &meta(), DenseOp::Gemm).unwrap();
        let graph = proto.graph.as_mut().unwrap();
        graph.node[0].attribute.push(pb::AttributeProto {
            name: "alpha".into(),
            r#type: pb::attribute_proto::AttributeType::Float as i32,
            f: 2.0,
            ..Default::default()
        });
        assert!(dense_chain(graph).is_none());
        let mut p = OnnxPolicy::from_bytes(&proto.encode_to_vec()).unwrap();
        assert_eq!(p.engine(), "tract");
        // ... and tract computes it with the doubled first layer.
        let mut doubled = n.clone();
        doubled.layers[0].weights.iter_mut().for_each(|w| *w *= 2.0);
        let x = [1.0, -2.0, 0.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0];
        let (want, got) = (doubled.q_values(&x), p.q_values(&x).unwrap());
        for k in 0..ACTIONS {
            assert!((want[k] - got[k]).abs() <= 1e-4 * want[k].abs().max(1.0));
        }
        // A raw_data initializer reads the same as float_data.
        let mut proto = model_proto(&n, &meta(), DenseOp::MatMulAdd).unwrap();
        let graph = proto.graph.as_mut().unwrap();
        for t in &mut graph.initializer {
            t.raw_data = t.float_data.iter().flat_map(|v| v.to_le_bytes()).collect();
            t.float_data.clear();
        }
        assert_eq!(dense_chain(graph), Some(n));
    }

    #[test]
    fn the_builtin_model_is_the_committed_d3qn() {
        // GIVEN the config's default model name and the committed file
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/d3qn.onnx");
        let file = std::fs::read(&path).expect("models/d3qn.onnx is committed");
        assert_eq!(BUILTIN_D3QN, file.as_slice());
        let cfg = crate::config::Config {
            policy: crate::config::PolicyConfig {
                kind: "onnx".into(),
                ..Default::default()
            },
            ..Default::default()
        };
        assert_eq!(cfg.policy.model.as_os_str(), BUILTIN_MODEL);
        // WHEN the daemon builds its policy from it, THEN it loads, as the file does
        let policy = crate::flight::Flight::policy_from_config(&cfg).expect("builtin loads");
        let from_file = OnnxPolicy::load(&path).unwrap();
        assert_eq!(policy.name(), crate::policy::Policy::name(&from_file));
    }

    #[test]
    fn argmax_ties_go_to_the_lowest_index_and_nan_never_wins() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0, 0.0, 3.0, 0.0, 0.0, 0.0]), 1);
        assert_eq!(argmax(&[0.0; ACTIONS]), 0);
        let mut q = [f32::NAN; ACTIONS];
        assert_eq!(argmax(&q), 0);
        q[5] = -1.0;
        assert_eq!(argmax(&q), 5);
    }

    #[test]
    fn another_layout_or_none_is_refused_by_key_and_values() {
        let mut n = net(1, 16);
        n.layout_version = LAYOUT_VERSION + 1;
        let e = OnnxPolicy::from_bytes(&export_onnx(&n, &meta()).unwrap()).unwrap_err();
        assert!(
            matches!(&e, OnnxError::BadMeta { key, .. } if key == LAYOUT_KEY),
            "{e}"
        );
        let text = e.to_string();
        assert!(
            text.contains("<bytes>") && text.contains(LAYOUT_KEY),
            "{text}"
        );
        assert!(
            text.contains(&format!("`{}`", LAYOUT_VERSION + 1)),
            "{text}"
        );
        assert!(
            text.contains(&format!("expected {LAYOUT_VERSION}")),
            "{text}"
        );

        // Without the key at all
        let mut proto = model_proto(&net(1, 16), &meta(), DenseOp::Gemm).unwrap();
        proto.metadata_props.retain(|e| e.key != LAYOUT_KEY);
        let e = OnnxPolicy::from_bytes(&proto.encode_to_vec()).unwrap_err();
        assert!(
            matches!(&e, OnnxError::MissingMeta { key, .. } if key == LAYOUT_KEY),
            "{e}"
        );
    }

    #[test]
    fn a_wrong_input_width_is_refused_before_tract() {
        let mut proto = model_proto(&net(2, 16), &meta(), DenseOp::Gemm).unwrap();
        let g = proto.graph.as_mut().unwrap();
        g.input[0] = value_info(
            INPUT_NAME,
            [
                pb::tensor_shape_proto::dimension::Value::DimValue(1),
                pb::tensor_shape_proto::dimension::Value::DimValue(12),
            ],
        );
        let e = OnnxPolicy::from_bytes(&proto.encode_to_vec()).unwrap_err();
        assert!(
            matches!(&e, OnnxError::Shape { which: "input", name, .. } if name == INPUT_NAME),
            "{e}"
        );
        assert!(e.to_string().contains("[1, 12]"), "{e}");
        // A batch of 4 fixed in the file is refused too (the policy feeds one observation).
        let g = proto.graph.as_mut().unwrap();
        g.input[0] = value_info(
            INPUT_NAME,
            [
                pb::tensor_shape_proto::dimension::Value::DimValue(4),
                pb::tensor_shape_proto::dimension::Value::DimValue(OBS_LEN as i64),
            ],
        );
        assert!(matches!(
            OnnxPolicy::from_bytes(&proto.encode_to_vec()),
            Err(OnnxError::Shape { which: "input", .. })
        ));
    }

    #[test]
    fn a_graph_that_lies_about_its_output_width_is_refused_by_tract_shapes() {
        // The last layer really has 7 outputs while the declared output says 8.
        let mut proto = model_proto(&net(3, 16), &meta(), DenseOp::Gemm).unwrap();
        let g = proto.graph.as_mut().unwrap();
        let w = g
            .initializer
            .iter_mut()
            .find(|t| t.name == "l2.weight")
            .unwrap();
        w.dims = vec![7, 16];
        w.float_data.truncate(7 * 16);
        let b = g
            .initializer
            .iter_mut()
            .find(|t| t.name == "l2.bias")
            .unwrap();
        b.dims = vec![7];
        b.float_data.truncate(7);
        assert!(OnnxPolicy::from_bytes(&proto.encode_to_vec()).is_err());
    }

    #[test]
    fn garbage_and_graphless_bytes_are_not_onnx() {
        let garbage: Vec<u8> = (0..200u32).map(|i| (i * 37 + 11) as u8).collect();
        let e = OnnxPolicy::from_bytes(&garbage).unwrap_err();
        assert!(matches!(e, OnnxError::NotOnnx { .. }), "{e}");
        let e = OnnxPolicy::from_bytes(&pb::ModelProto::default().encode_to_vec()).unwrap_err();
        assert!(matches!(e, OnnxError::NotOnnx { .. }), "{e}");
    }

    #[test]
    fn a_missing_file_names_the_path_and_write_then_load_works() {
        let dir = std::env::temp_dir().join(format!("relax-onnx-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let missing = dir.join("no-such-model.onnx");
        let e = OnnxPolicy::load(&missing).unwrap_err();
        assert!(matches!(e, OnnxError::Io { .. }), "{e}");
        assert!(e.to_string().contains("no-such-model.onnx"), "{e}");

        let path = dir.join("policy.onnx");
        let n = net(4, 32);
        write_onnx(&path, &n, &meta()).unwrap();
        assert!(!dir.join("policy.onnx.tmp").exists());
        let mut p = OnnxPolicy::load(&path).unwrap();
        assert_eq!(p.file(), path.display().to_string());
        let x = [1.0; OBS_LEN];
        let (a, b) = (p.q_values(&x).unwrap(), n.q_values(&x));
        for k in 0..ACTIONS {
            assert!((a[k] - b[k]).abs() <= 1e-5 * b[k].abs().max(1.0));
        }
        // A bad number in the card names its key
        let mut proto = model_proto(&n, &meta(), DenseOp::Gemm).unwrap();
        for e in &mut proto.metadata_props {
            if e.key == "relax.seed" {
                e.value = "seven".into();
            }
        }
        std::fs::write(&path, proto.encode_to_vec()).unwrap();
        let e = OnnxPolicy::load(&path).unwrap_err();
        assert!(e.to_string().contains("relax.seed") && e.to_string().contains("policy.onnx"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_invalid_network_is_not_exported_and_the_policy_is_send() {
        let mut n = net(5, 16);
        n.layers[1].inputs = 15;
        assert!(matches!(
            export_onnx(&n, &meta()),
            Err(OnnxError::Network(_))
        ));
        fn send<T: Send>() {}
        send::<OnnxPolicy>();
    }
}
