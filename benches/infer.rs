//! One Q-network inference, as the re-planner runs it once per decision: the ONNX policy
//! ([`relax::policy::OnnxPolicy::preferences`]) on each engine (tract, and the dense kernel
//! that `auto` picks for a plain dense/ReLU graph) against the pure-Rust reference
//! [`relax::policy::QNetwork::q_values`], for 11-64-64-8 and 11-128-128-8 folded networks, and
//! both ways of writing a dense layer in the ONNX graph (Gemm, MatMul+Add).
//!
//! Run: `cargo bench --bench infer`. Criterion prints the time per inference. The
//! target is 5 us median.

use criterion::{Criterion, criterion_group, criterion_main};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use relax::policy::onnx::{DenseOp, ModelMeta, OnnxEngine, OnnxPolicy, export_onnx_with};
use relax::policy::{ACTIONS, DenseLayer, LAYOUT_VERSION, OBS_LEN, Observation, Policy, QNetwork};
use std::hint::black_box;
use std::path::Path;

fn layer(rng: &mut ChaCha8Rng, inputs: usize, outputs: usize, relu: bool) -> DenseLayer {
    DenseLayer::random(rng, inputs, outputs, relu, (0.3, 0.1))
}

fn net(hidden: usize) -> QNetwork {
    let mut rng = ChaCha8Rng::seed_from_u64(hidden as u64);
    QNetwork {
        layout_version: LAYOUT_VERSION,
        layers: vec![
            layer(&mut rng, OBS_LEN, hidden, true),
            layer(&mut rng, hidden, hidden, true),
            layer(&mut rng, hidden, ACTIONS, false),
        ],
    }
}

fn bench(c: &mut Criterion) {
    let obs = Observation::from_array([3.0, -1.5, 0.2, 4.0, 2.5, 8.0, 12.0, 0.6, 3.3, 7.0, 9.9]);
    let meta = ModelMeta {
        algorithm: "d3qn".into(),
        ..Default::default()
    };
    for hidden in [64, 128] {
        let n = net(hidden);
        let x = obs.to_array();
        c.bench_function(&format!("qnet_rust_11-{hidden}-{hidden}-8"), |b| {
            b.iter(|| black_box(n.q_values(black_box(&x))))
        });
        for (op, tag) in [(DenseOp::Gemm, "gemm"), (DenseOp::MatMulAdd, "matmul_add")] {
            // The benchmark's own network: export cannot fail for a valid one.
            let bytes = export_onnx_with(&n, &meta, op).expect("valid network exports");
            for engine in [OnnxEngine::Tract, OnnxEngine::Auto] {
                let mut p = OnnxPolicy::from_bytes_with(&bytes, "<bench>", engine)
                    .expect("exported model loads");
                let name = format!("onnx_{}_{tag}_11-{hidden}-{hidden}-8", p.engine());
                c.bench_function(&name, |b| {
                    b.iter(|| black_box(p.preferences(black_box(&obs))))
                });
            }
        }
    }
    // The committed model, as relaxd loads it.
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/d3qn.onnx");
    for engine in [OnnxEngine::Tract, OnnxEngine::Auto] {
        let mut p = OnnxPolicy::load_with(&path, engine).expect("models/d3qn.onnx loads");
        c.bench_function(&format!("models_d3qn_{}", p.engine()), |b| {
            b.iter(|| black_box(p.preferences(black_box(&obs))))
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
