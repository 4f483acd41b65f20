//! One Q-network inference, as the re-planner runs it once per decision: the tract-run ONNX
//! policy ([`relax::policy::OnnxPolicy::preferences`]) against the pure-Rust
//! [`relax::policy::QNetwork::q_values`], for 11-64-64-8 and 11-128-128-8 folded networks,
//! and both ways of writing a dense layer in the ONNX graph (Gemm, MatMul+Add).
//!
//! Run: `cargo bench --bench infer`. Criterion prints the time per inference.

use criterion::{Criterion, criterion_group, criterion_main};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use relax::policy::onnx::{DenseOp, ModelMeta, OnnxPolicy, export_onnx_with};
use relax::policy::{ACTIONS, DenseLayer, LAYOUT_VERSION, OBS_LEN, Observation, Policy, QNetwork};
use std::hint::black_box;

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
            let mut p = OnnxPolicy::from_bytes(&bytes).expect("exported model loads");
            c.bench_function(&format!("onnx_tract_{tag}_11-{hidden}-{hidden}-8"), |b| {
                b.iter(|| black_box(p.preferences(black_box(&obs))))
            });
        }
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
