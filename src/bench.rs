//! `effloc bench`: the in-process ceiling. CPU seconds per image for decoding +
//! preprocessing and for ONNX Runtime inference, measured as process CPU time (not
//! wall time x threads: ONNX Runtime's idle threads spin and burn CPU), and the
//! throughput the machine could reach if nothing else were wasted.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::confidence::{score, SceneIndex};
use crate::engine::model::{Engine, Threads};
use crate::image::decode::ImageLimits;
use crate::image::preprocess::Preprocessor;
use crate::pose::{angle_between_deg, Pose};

/// The frames measured: the test fixtures at typical camera sizes and qualities.
pub const FRAMES: [&str; 4] =
    ["street_640x480_q75.jpg", "street_640x480_q90.jpg", "plaza_1280x960_q75.jpg", "plaza_1280x960_q90.jpg"];

fn process_cpu() -> Duration {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    Duration::new(ts.tv_sec as u64, ts.tv_nsec as u32)
}

/// Runs `f` until `budget` of wall time (at least `min_runs`); returns CPU and wall
/// seconds per run.
fn measure(min_runs: usize, budget: Duration, mut f: impl FnMut()) -> (f64, f64) {
    f(); // warm
    let (cpu0, wall0) = (process_cpu(), Instant::now());
    let mut runs = 0;
    while runs < min_runs || wall0.elapsed() < budget {
        f();
        runs += 1;
    }
    ((process_cpu() - cpu0).as_secs_f64() / runs as f64, wall0.elapsed().as_secs_f64() / runs as f64)
}

/// One benchmark frame's decode and preprocessing, both ways a JPEG can be decoded.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PreprocessRow {
    /// The frame's file name.
    pub frame: String,
    /// CPU ms of the exact decode (full size, then resampled) and the preprocessing.
    pub exact_cpu_ms: f64,
    /// CPU ms with the JPEG decoded at a reduced DCT scale.
    pub dct_scaled_cpu_ms: f64,
    /// Pose difference of the DCT-scaled pipeline against the exact one.
    pub dct_position_diff_m: f64,
    /// The same difference in orientation, degrees.
    pub dct_rotation_diff_deg: f64,
}

/// Inference at one session setting and batch size.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InferenceRow {
    /// ONNX Runtime's intra-op threads.
    pub intra_threads: usize,
    /// Whether those threads spin between runs.
    pub spinning: bool,
    /// Images per run.
    pub batch: usize,
    /// Process CPU per image, ms (what bounds throughput on a busy machine).
    pub cpu_ms_per_image: f64,
    /// Wall-clock time per run, ms (what a lone request waits).
    pub wall_ms_per_batch: f64,
}

/// The confidence's cost per frame: the nearest-neighbour search over an index of
/// `frames` training frames and the score.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ConfidenceRow {
    /// Which index: the model's own, or a random one of that size.
    pub index: String,
    /// Training frames in the index.
    pub frames: usize,
    /// Descriptor width.
    pub dim: usize,
    /// CPU per query frame, microseconds.
    pub cpu_us_per_frame: f64,
    /// The index's memory, MiB.
    pub index_mib: f64,
}

/// `effloc bench`'s report: the in-process ceiling of one model on this machine.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CeilingReport {
    /// The model measured.
    pub model: PathBuf,
    /// Its network variant (from its metadata).
    pub variant: String,
    /// The cores the ceiling assumes busy.
    pub cores: usize,
    /// Each benchmark frame's decode and preprocessing.
    pub preprocess: Vec<PreprocessRow>,
    /// Inference at each setting and batch size.
    pub inference: Vec<InferenceRow>,
    /// Best inference CPU ms per image over all settings and batch sizes.
    pub best_inference_cpu_ms: f64,
    /// cores / (exact preprocess of 1280x960 q90 + best inference), images/s.
    pub ceiling_exact: f64,
    /// The same with DCT-scaled decoding.
    pub ceiling_dct_scaled: f64,
    /// The confidence's cost on the model's index and on larger random ones.
    pub confidence: Vec<ConfidenceRow>,
}

/// Times the confidence on the model's own index (if it has one) and on random
/// indexes of 10 k and 100 k frames of the same width.
fn confidence_rows(model: &Path) -> anyhow::Result<Vec<ConfidenceRow>> {
    let (_, own) = SceneIndex::split_from_model(&std::fs::read(model)?)?;
    let dim = own.as_ref().map_or(288, SceneIndex::dim);
    let mut indexes: Vec<(String, SceneIndex)> = own.into_iter().map(|i| ("the model's own".to_string(), i)).collect();
    for frames in [10_000, 100_000] {
        indexes.push(("random".to_string(), SceneIndex::random(frames, dim, frames as u64)));
    }
    let query: Vec<f32> = (0..dim).map(|i| ((i * 7919) % 97) as f32 / 97.0 - 0.5).collect();
    let pose = Pose::from_output(
        &[0.1, 0.2, 0.3, 0.1, 0.2, 0.3],
        &crate::pose::TranslationStats { mean: [0.0; 3], std: [1.0; 3] },
    );
    Ok(indexes
        .into_iter()
        .map(|(label, index)| {
            let (cpu, _) = measure(20, Duration::from_millis(1000), || {
                std::hint::black_box(score::assess(&index, &query, &pose));
            });
            ConfidenceRow {
                index: label,
                frames: index.len(),
                dim,
                cpu_us_per_frame: cpu * 1e6,
                index_mib: index.memory_bytes() as f64 / (1 << 20) as f64,
            }
        })
        .collect())
}

/// Measures `model` on the frames of `frames_dir` (decode, preprocessing, inference at
/// each setting, the confidence) in this process, one thing at a time.
pub fn run(env: &ort::environment::Environment, model: &Path, frames_dir: &Path) -> anyhow::Result<CeilingReport> {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let engine = Engine::load(env, model, Threads::Own { intra_threads: 1, spinning: false })?;
    let spec = engine.spec().clone();
    let limits = ImageLimits { max_pixels: u64::MAX, min_side: 1 };
    let exact = Preprocessor::new(spec.preprocess_spec(), limits);
    let scaled = exact.clone().with_dct_scaling(true);

    let mut preprocess = Vec::new();
    for frame in FRAMES {
        let bytes = std::fs::read(frames_dir.join(frame))?;
        let mut slot = vec![0f32; exact.output_len()];
        let (exact_cpu, _) = measure(20, Duration::from_millis(800), || {
            exact.prepare(&bytes, &mut slot).expect("fixture decodes");
        });
        let exact_slot = slot.clone();
        let (scaled_cpu, _) = measure(20, Duration::from_millis(800), || {
            scaled.prepare(&bytes, &mut slot).expect("fixture decodes");
        });
        let both = [exact_slot, slot].concat();
        let rows = engine.run(&both, 2)?;
        let (a, b) =
            (Pose::from_output(&rows[0].pose, &spec.translation), Pose::from_output(&rows[1].pose, &spec.translation));
        let position = (0..3).map(|i| (a.position[i] - b.position[i]).powi(2)).sum::<f64>().sqrt();
        preprocess.push(PreprocessRow {
            frame: frame.to_string(),
            exact_cpu_ms: exact_cpu * 1e3,
            dct_scaled_cpu_ms: scaled_cpu * 1e3,
            dct_position_diff_m: position,
            dct_rotation_diff_deg: angle_between_deg(a.orientation, b.orientation),
        });
    }

    let mut inference = Vec::new();
    for (intra_threads, spinning) in [(1, false), (2, false), (2, true)] {
        let engine = Engine::load(env, model, Threads::Own { intra_threads, spinning })?;
        for batch in [1, 2, 4, 8] {
            let input = vec![0.1f32; batch * spec.image_len()];
            let (cpu, wall) = measure(5, Duration::from_millis(1500), || {
                engine.run(&input, batch).expect("inference");
            });
            inference.push(InferenceRow {
                intra_threads,
                spinning,
                batch,
                cpu_ms_per_image: cpu * 1e3 / batch as f64,
                wall_ms_per_batch: wall * 1e3,
            });
        }
    }
    let best_inference_cpu_ms = inference.iter().map(|r| r.cpu_ms_per_image).fold(f64::INFINITY, f64::min);
    let big = preprocess.iter().find(|r| r.frame == "plaza_1280x960_q90.jpg").expect("1280x960 q90 frame");
    let ceiling = |pre_ms: f64| cores as f64 / ((pre_ms + best_inference_cpu_ms) / 1e3);
    Ok(CeilingReport {
        model: model.to_path_buf(),
        variant: spec.variant.clone(),
        cores,
        ceiling_exact: ceiling(big.exact_cpu_ms),
        ceiling_dct_scaled: ceiling(big.dct_scaled_cpu_ms),
        preprocess,
        inference,
        best_inference_cpu_ms,
        confidence: confidence_rows(model)?,
    })
}

impl CeilingReport {
    /// The report as BENCHMARKS.md's tables.
    pub fn markdown(&self) -> String {
        let mut out = String::new();
        out.push_str(&format!(
            "In-process ceiling ({} variant, {} cores), CPU time per image (process CPU clock):\n\n",
            self.variant, self.cores
        ));
        out.push_str("| frame | decode + preprocess, exact (ms) | DCT-scaled (ms) | DCT-scaled pose difference |\n| --- | --- | --- | --- |\n");
        for r in &self.preprocess {
            out.push_str(&format!(
                "| {} | {:.1} | {:.1} | {:.2e} m, {:.2e} deg |\n",
                r.frame, r.exact_cpu_ms, r.dct_scaled_cpu_ms, r.dct_position_diff_m, r.dct_rotation_diff_deg
            ));
        }
        out.push_str(
            "\n| ONNX Runtime setting | batch | CPU ms / image | wall ms / batch |\n| --- | --- | --- | --- |\n",
        );
        for r in &self.inference {
            out.push_str(&format!(
                "| {} intra-op thread{}, spinning {} | {} | {:.1} | {:.1} |\n",
                r.intra_threads,
                if r.intra_threads > 1 { "s" } else { "" },
                if r.spinning { "on" } else { "off" },
                r.batch,
                r.cpu_ms_per_image,
                r.wall_ms_per_batch
            ));
        }
        out.push_str(&format!(
            "\nCeiling = cores / (preprocess + best inference CPU per image): **{:.1} images/s** exact, **{:.1} images/s** with DCT-scaled decoding (1280x960 q90; best inference {:.1} CPU ms/image).\n",
            self.ceiling_exact, self.ceiling_dct_scaled, self.best_inference_cpu_ms
        ));
        out.push_str("\nThe confidence per frame (nearest-neighbour search over the scene index + score, one core):\n\n| index | frames | descriptor width | CPU us / frame | index MiB |\n| --- | --- | --- | --- | --- |\n");
        for r in &self.confidence {
            out.push_str(&format!(
                "| {} | {} | {} | {:.1} | {:.1} |\n",
                r.index, r.frames, r.dim, r.cpu_us_per_frame, r.index_mib
            ));
        }
        out
    }
}
