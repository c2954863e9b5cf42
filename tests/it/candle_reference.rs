//! The served numbers are the network's numbers: an independent candle
//! implementation of EffLoc against ONNX Runtime, the PyTorch golden outputs and a
//! running server. Each check prints the measured difference.

use crate::common;
use crate::reference;

use std::path::Path;

use common::{angle_deg, fixture, golden, Quat, Server};
use effloc::engine::model::{Engine, Threads};
use effloc::image::decode::ImageLimits;
use effloc::image::preprocess::Preprocessor;
use effloc::pose::{Pose, TranslationStats};
use reference::{batch, to_rows, BiasIndexing, EffLocReference};

const TOLERANCE: f32 = 1e-4;
const FRAMES: [&str; 4] =
    ["street_640x480_q90.jpg", "plaza_1280x960_q90.jpg", "portrait_480x640_q90.jpg", "corridor_800x600.png"];

fn engine(model: &Path) -> Engine {
    let (env, _) =
        effloc::engine::runtime::init(None, Default::default()).expect("ONNX Runtime (scripts/fetch-onnxruntime.sh)");
    Engine::load(&env, model, Threads::Shared).expect("model loads")
}

/// The fixture frames through the server's own preprocessing.
fn inputs(engine: &Engine, files: &[&str]) -> Vec<Vec<f32>> {
    let pre = Preprocessor::new(engine.spec().preprocess_spec(), ImageLimits { max_pixels: u64::MAX, min_side: 1 });
    files
        .iter()
        .map(|f| {
            let mut slot = vec![0f32; pre.output_len()];
            pre.prepare(&fixture(f), &mut slot).unwrap();
            slot
        })
        .collect()
}

fn max_diff(a: &[[f32; 6]], b: &[[f32; 6]]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs())).fold(0.0, f32::max)
}

/// candle vs ONNX Runtime on the same tensors at batch 1 and 4; returns the worst.
fn candle_vs_onnxruntime(model: &Path, weights: &Path, label: &str) -> f32 {
    let engine = engine(model);
    let reference = EffLocReference::load(weights).expect("safetensors load");
    let slots = inputs(&engine, &FRAMES);
    let size = engine.spec().input_size as usize;
    let mut worst = 0f32;
    for n in [1, 4] {
        let flat: Vec<f32> = slots[..n].iter().flatten().copied().collect();
        let served: Vec<[f32; 6]> = engine.run(&flat, n).unwrap().into_iter().map(|o| o.pose).collect();
        let candle = to_rows(&reference.forward(&batch(&slots[..n], size).unwrap()).unwrap()).unwrap();
        let diff = max_diff(&served, &candle);
        println!("{label} batch {n}: max |candle - onnxruntime| = {diff:.2e}");
        worst = worst.max(diff);
    }
    worst
}

#[test]
fn candle_matches_onnxruntime_on_the_tiny_fixture() {
    let f = common::fixtures();
    let diff = candle_vs_onnxruntime(&f.join("tiny.onnx"), &f.join("tiny.safetensors"), "tiny");
    assert!(diff <= TOLERANCE, "{diff}");
}

#[test]
fn candle_matches_onnxruntime_on_the_full_size_effloc_export() {
    // Written by `scripts/setup.sh --test` (`python -m effloc.export --variant effloc`):
    // a seeded random M5 whose every layer matters (see models/README.md).
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join(".cache/test-models");
    let (onnx, weights) = (models.join("effloc-random.onnx"), models.join("effloc-random.safetensors"));
    assert!(onnx.is_file() && weights.is_file(), "run scripts/setup.sh --test to export {}", onnx.display());
    let reference = EffLocReference::load(&weights).unwrap();
    assert_eq!(reference.metadata.get("effloc.variant").map(String::as_str), Some("effloc"));
    let diff = candle_vs_onnxruntime(&onnx, &weights, "effloc (M5)");
    assert!(diff <= TOLERANCE, "{diff}");
}

#[test]
fn candle_matches_the_pytorch_golden_outputs() {
    let f = common::fixtures();
    let engine = engine(&f.join("tiny.onnx"));
    let reference = EffLocReference::load(&f.join("tiny.safetensors")).unwrap();
    let frames = golden();
    let files: Vec<&str> = frames.iter().map(|g| g.file.as_str()).collect();
    let candle = to_rows(&reference.forward(&batch(&inputs(&engine, &files), 256).unwrap()).unwrap()).unwrap();
    let pytorch: Vec<[f32; 6]> = frames.iter().map(|g| g.output.map(|v| v as f32)).collect();
    let diff = max_diff(&candle, &pytorch);
    println!("max |candle - pytorch golden| over {} frames = {diff:.2e}", frames.len());
    assert!(diff <= TOLERANCE, "{diff}");
}

fn translation(engine: &Engine) -> TranslationStats {
    engine.spec().translation
}

#[tokio::test(flavor = "multi_thread")]
async fn served_poses_are_the_reference_network_poses() {
    let f = common::fixtures();
    let engine = engine(&f.join("tiny.onnx"));
    let reference = EffLocReference::load(&f.join("tiny.safetensors")).unwrap();
    let stats = translation(&engine);
    let server = Server::start(&[]);
    server.wait_ready().await;
    let (mut worst_position, mut worst_angle) = (0f64, 0f64);
    for file in FRAMES {
        let served = common::post_fixture(&server, file).await;
        let raw = to_rows(&reference.forward(&batch(&inputs(&engine, &[file]), 256).unwrap()).unwrap()).unwrap()[0];
        let expected = Pose::from_output(&raw, &stats);
        for i in 0..3 {
            worst_position = worst_position.max((served["position"][i].as_f64().unwrap() - expected.position[i]).abs());
        }
        let q: Quat = serde_json::from_value(served["orientation"].clone()).unwrap();
        let e = expected.orientation;
        worst_angle = worst_angle.max(angle_deg(q, Quat { w: e.w, x: e.x, y: e.y, z: e.z }));
    }
    println!(
        "served vs candle reference: max |dposition| = {worst_position:.2e} m, max rotation = {worst_angle:.2e} deg"
    );
    assert!(worst_position <= 1e-4, "{worst_position}");
    assert!(worst_angle <= 1e-3, "{worst_angle}");
}

/// The cross-checks must be able to fail: a broken preprocessing or a mis-indexed
/// attention bias moves the output far past the tolerance.
#[test]
fn the_cross_check_catches_deliberate_breakage() {
    let f = common::fixtures();
    let engine = engine(&f.join("tiny.onnx"));
    let slots = inputs(&engine, &FRAMES);
    let flat: Vec<f32> = slots.iter().flatten().copied().collect();
    let served: Vec<[f32; 6]> = engine.run(&flat, slots.len()).unwrap().into_iter().map(|o| o.pose).collect();
    let plane = 256 * 256;

    let bgr: Vec<Vec<f32>> =
        slots.iter().map(|s| [&s[2 * plane..], &s[plane..2 * plane], &s[..plane]].concat()).collect();
    // mean/std swapped is (v/255 - 0.5)/0.5 vs (v/255 - 0.5)/0.5 here (both 0.5), so
    // break the statistics the way a wrong metadata read would: ImageNet's.
    let imagenet: Vec<Vec<f32>> = slots
        .iter()
        .map(|s| {
            let (mean, std) = ([0.485f32, 0.456, 0.406], [0.229f32, 0.224, 0.225]);
            s.iter().enumerate().map(|(i, v)| ((v * 0.5 + 0.5) - mean[i / plane]) / std[i / plane]).collect()
        })
        .collect();
    let reference = EffLocReference::load(&f.join("tiny.safetensors")).unwrap();
    for (what, broken) in [("BGR channel order", &bgr), ("wrong mean/std", &imagenet)] {
        let out = to_rows(&reference.forward(&batch(broken, 256).unwrap()).unwrap()).unwrap();
        let diff = max_diff(&served, &out);
        println!("{what}: max difference {diff:.2e}");
        assert!(diff > 100.0 * TOLERANCE, "{what} went unnoticed ({diff})");
    }
    let misindexed = EffLocReference::load_with(&f.join("tiny.safetensors"), BiasIndexing::Transposed).unwrap();
    let out = to_rows(&misindexed.forward(&batch(&slots, 256).unwrap()).unwrap()).unwrap();
    let diff = max_diff(&served, &out);
    println!("transposed attention-bias index: max difference {diff:.2e}");
    assert!(diff > 100.0 * TOLERANCE, "mis-indexed attention bias went unnoticed ({diff})");
}
