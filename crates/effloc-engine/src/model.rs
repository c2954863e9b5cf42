//! The model file: `ModelSpec` (what the ONNX file says about itself) and `Engine`
//! (one ONNX Runtime session that runs batches of preprocessed images).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ort::environment::Environment;
use ort::session::builder::{GraphOptimizationLevel, PrepackedWeights};
use ort::session::Session;
use ort::value::{TensorElementType, TensorRef, ValueType};
use serde::Serialize;

use crate::shared_run::{self, RunNames};
use effloc_core::onnx_metadata::split_off;
use effloc_core::pose::TranslationStats;
use effloc_image::preprocess::PreprocessSpec;

/// Number of values per image in the network's output: [t_norm (3), log q (3)].
pub(crate) const OUTPUT_WIDTH: usize = 6;
const OUTPUT_LAYOUT: &str = "t_norm_x,t_norm_y,t_norm_z,log_q_x,log_q_y,log_q_z";

/// Why a model file cannot become a session; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// ONNX Runtime cannot read or build it.
    #[error("{path}: cannot open model: {message}")]
    Open {
        /// The model file.
        path: PathBuf,
        /// ONNX Runtime's words.
        message: String,
    },
    /// A model, but not an EffLoc export (its signature or metadata are not ours).
    #[error("{path}: not an EffLoc model: {problem}")]
    NotEffLoc {
        /// The model file.
        path: PathBuf,
        /// What is missing or wrong.
        problem: String,
    },
}

/// Why one inference failed.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// ONNX Runtime's error (for the log, not the client).
    #[error("inference failed: {0}")]
    Run(String),
    /// The output is not `[batch, 6]` (plus the descriptor).
    #[error("model returned {got} values for a batch of {batch}, expected {expected}")]
    OutputShape {
        /// Values returned.
        got: usize,
        /// The batch run.
        batch: usize,
        /// Values expected for it.
        expected: usize,
    },
}

/// Everything the service needs to use the model correctly, read from the file's
/// `effloc.*` metadata_props: nothing here is hard-coded.
#[derive(Debug, Clone, Serialize)]
pub struct ModelSpec {
    /// The file it was read from.
    pub path: PathBuf,
    /// `effloc.name`.
    pub name: String,
    /// The network variant (`effloc`, `small`, `posenet`, ...).
    pub variant: String,
    /// The scene it was trained on and serves (`effloc.scene`).
    pub scene: String,
    /// False for seeded random weights.
    pub trained: bool,
    /// `fp32` or `int8` (quantized); files exported before the key existed are fp32.
    pub precision: String,
    /// Network input: [N, 3, input_size, input_size].
    pub input_size: u32,
    /// Shorter-side resize before the centre crop.
    pub resize: u32,
    /// The centre crop's side.
    pub crop: u32,
    /// The resize's filter (`bilinear`, as the training pipeline's).
    pub interpolation: String,
    /// Per-channel mean of the normalisation.
    pub mean: [f32; 3],
    /// Per-channel standard deviation of the normalisation.
    pub std: [f32; 3],
    /// The training set's position statistics (the output is normalised by them).
    pub translation: TranslationStats,
    /// What the six pose outputs are, in order.
    pub output_layout: String,
    /// The input tensor's name.
    pub input_name: String,
    /// The pose output's name.
    pub output_name: String,
    /// The image descriptor output (`descriptor` [N, D]) and its width D, when the
    /// export has one (`python -m effloc.index` adds it with the scene index).
    pub descriptor: Option<(String, usize)>,
    /// The file's whole metadata map, for /v1/models and `effloc inspect`.
    pub metadata: BTreeMap<String, String>,
}

impl ModelSpec {
    /// The model as the model lists describe it to `audience`: its identity, input and
    /// preprocessing; for the operator also its signature, statistics and metadata.
    pub fn description(&self, audience: Audience) -> ModelDescription {
        let operator = audience == Audience::Operator;
        let internals = operator.then(|| ModelInternals {
            output: TensorDescription {
                name: self.output_name.clone(),
                shape: vec![BATCH.into(), 6.into()],
                dtype: FLOAT32,
                layout: Some(self.output_layout.clone()),
            },
            descriptor: self.descriptor.as_ref().map(|(name, width)| TensorDescription {
                name: name.clone(),
                shape: vec![BATCH.into(), (*width).into()],
                dtype: FLOAT32,
                layout: None,
            }),
            translation: self.translation,
            metadata: self.metadata.clone(),
        });
        ModelDescription {
            name: self.name.clone(),
            variant: self.variant.clone(),
            scene: self.scene.clone(),
            trained: self.trained,
            precision: self.precision.clone(),
            input: InputDescription {
                name: operator.then(|| self.input_name.clone()),
                size: self.input_size,
                dtype: operator.then_some(FLOAT32),
            },
            preprocessing: PreprocessingDescription {
                resize: self.resize,
                crop: self.crop,
                interpolation: self.interpolation.clone(),
                mean: self.mean,
                std: self.std,
            },
            internals,
        }
    }

    /// What the image pipeline needs of the model's metadata.
    pub fn preprocess_spec(&self) -> PreprocessSpec {
        PreprocessSpec { resize: self.resize, crop: self.crop, mean: self.mean, std: self.std }
    }

    /// Floats in one image's slot of the input tensor.
    pub fn image_len(&self) -> usize {
        3 * self.input_size as usize * self.input_size as usize
    }

    fn from_session(path: &Path, session: &Session) -> Result<ModelSpec, ModelError> {
        let bad = |problem: String| ModelError::NotEffLoc { path: path.to_path_buf(), problem };
        let meta = session.metadata().map_err(|e| bad(format!("unreadable metadata: {e}")))?;
        let keys = meta.custom_keys().map_err(|e| bad(format!("unreadable metadata: {e}")))?;
        let metadata: BTreeMap<String, String> =
            keys.into_iter().filter_map(|k| meta.custom(&k).map(|v| (k, v))).collect();
        let get = |key: &str| {
            metadata
                .get(key)
                .cloned()
                .ok_or_else(|| bad(format!("metadata key `{key}` is missing (export with `python -m effloc.export`)")))
        };
        let number = |key: &str| -> Result<u32, ModelError> {
            let v = get(key)?;
            v.parse::<u32>()
                .ok()
                .filter(|n| *n > 0)
                .ok_or_else(|| bad(format!("`{key}` = {v:?} is not a positive integer")))
        };
        let triple = |key: &str| -> Result<[f64; 3], ModelError> {
            let v = get(key)?;
            serde_json::from_str::<[f64; 3]>(&v).map_err(|_| bad(format!("`{key}` = {v:?} is not a list of 3 numbers")))
        };
        let positive = |key: &str| -> Result<[f64; 3], ModelError> {
            let v = triple(key)?;
            if v.iter().all(|x| *x > 0.0 && x.is_finite()) {
                Ok(v)
            } else {
                Err(bad(format!("`{key}` = {v:?} must be positive")))
            }
        };

        let input_size = number("effloc.input_size")?;
        let crop = number("effloc.crop")?;
        let resize = number("effloc.resize")?;
        if crop != input_size || resize < crop {
            return Err(bad(format!("crop {crop} must equal input size {input_size} and be <= resize {resize}")));
        }
        let interpolation = get("effloc.interpolation")?;
        if interpolation != "bilinear" {
            return Err(bad(format!("interpolation {interpolation:?} is not supported (bilinear only)")));
        }
        let output_layout = get("effloc.output_layout")?;
        if output_layout != OUTPUT_LAYOUT {
            return Err(bad(format!("output layout {output_layout:?}, expected {OUTPUT_LAYOUT:?}")));
        }
        let trained = match get("effloc.trained")?.as_str() {
            "true" => true,
            "false" => false,
            other => return Err(bad(format!("`effloc.trained` = {other:?}, expected true or false"))),
        };
        let precision = metadata.get("effloc.precision").cloned().unwrap_or_else(|| "fp32".to_string());
        if precision != "fp32" && precision != "int8" {
            return Err(bad(format!("`effloc.precision` = {precision:?}, expected fp32 or int8")));
        }
        let (input_name, output_name, descriptor) = check_signature(session, input_size).map_err(bad)?;
        let f32s = |v: [f64; 3]| v.map(|x| x as f32);
        Ok(ModelSpec {
            path: path.to_path_buf(),
            name: get("effloc.name")?,
            variant: get("effloc.variant")?,
            scene: get("effloc.scene")?,
            trained,
            precision,
            input_size,
            resize,
            crop,
            interpolation,
            mean: f32s(triple("effloc.mean")?),
            std: f32s(positive("effloc.std")?),
            translation: TranslationStats {
                mean: triple("effloc.translation_mean")?,
                std: positive("effloc.translation_std")?,
            },
            output_layout,
            input_name,
            output_name,
            descriptor,
            metadata,
        })
    }
}

/// Name of the optional second output, the image descriptor.
pub(crate) const DESCRIPTOR_OUTPUT: &str = "descriptor";

/// A named output of the model: (name, width).
type NamedOutput = (String, usize);

/// EffLoc's signature: one float32 input [N, 3, S, S], one float32 output [N, 6] and
/// optionally the float32 `descriptor` [N, D], N dynamic. Returns the input's and the
/// pose output's names, and the descriptor's name and width.
fn check_signature(session: &Session, size: u32) -> Result<(String, String, Option<NamedOutput>), String> {
    let (inputs, all_outputs) = (session.inputs(), session.outputs());
    let (descriptors, outputs): (Vec<_>, Vec<_>) = all_outputs.iter().partition(|o| o.name() == DESCRIPTOR_OUTPUT);
    if inputs.len() != 1 || outputs.len() != 1 {
        return Err(format!(
            "expected 1 input and 1 pose output (plus an optional `{DESCRIPTOR_OUTPUT}`), found {} and {}",
            inputs.len(),
            all_outputs.len()
        ));
    }
    let dims = |t: &ValueType| -> Option<Vec<i64>> {
        match t {
            ValueType::Tensor { ty: TensorElementType::Float32, shape, .. } => Some(shape.to_vec()),
            _ => None,
        }
    };
    let s = i64::from(size);
    let input = dims(inputs[0].dtype());
    match input.as_deref() {
        Some([n, 3, h, w]) if *n <= 0 && *h == s && *w == s => {}
        _ => {
            return Err(format!(
                "input `{}` is {:?}, expected float32 [batch, 3, {s}, {s}] with a dynamic batch",
                inputs[0].name(),
                inputs[0].dtype()
            ))
        }
    }
    match dims(outputs[0].dtype()).as_deref() {
        Some([n, 6]) if *n <= 0 => {}
        _ => {
            return Err(format!(
                "output `{}` is {:?}, expected float32 [batch, 6] with a dynamic batch",
                outputs[0].name(),
                outputs[0].dtype()
            ))
        }
    }
    let descriptor = match descriptors.first() {
        None => None,
        Some(d) => match dims(d.dtype()).as_deref() {
            Some([n, width]) if *n <= 0 && *width > 0 => Some((d.name().to_string(), *width as usize)),
            _ => return Err(format!("output `{}` is {:?}, expected float32 [batch, D]", d.name(), d.dtype())),
        },
    };
    Ok((inputs[0].name().to_string(), outputs[0].name().to_string(), descriptor))
}

/// One image's outputs: the raw pose and, when the model has one, its descriptor.
#[derive(Debug, Clone, PartialEq)]
pub struct RawOutput {
    /// `[t_norm, log q]` as the network gives it.
    pub pose: [f32; OUTPUT_WIDTH],
    /// Empty for a model without a descriptor output.
    pub descriptor: Vec<f32>,
}

/// Whose threads a session runs on.
#[derive(Debug, Clone, Copy)]
pub enum Threads {
    /// The environment's intra-op pool (`runtime::SharedPool`), shared by every
    /// session built this way: the lone-request sessions of every scene.
    Shared,
    /// A pool of its own; with 1 thread, none: the calling thread runs the graph (the
    /// inference workers' sessions, run by every worker at once).
    Own {
        /// Threads of its pool.
        intra_threads: usize,
        /// Whether they spin between ops.
        spinning: bool,
    },
}

/// A model optimised once by ONNX Runtime (every graph optimisation, for this CPU)
/// and kept in ONNX Runtime's own format, so that building a session from it takes no
/// optimisation. Two sessions of a version (the workers' and the lone-request one) use
/// its bytes in place as their weights and share one copy (`session`); a version's only
/// session owns its weights instead (`into_session`): ONNX Runtime then frees every
/// weight it repacks for its kernels, and the bytes go once the session is built.
pub struct OptimizedModel {
    bytes: Box<[u8]>,
    /// The weights ONNX Runtime repacks for its kernels, shared by the sessions too.
    prepacked: PrepackedWeights,
}

impl OptimizedModel {
    /// Optimises `onnx` (a model without its scene index) and writes the result to
    /// `out` (ONNX Runtime writes it to a file only), then reads it back; the caller
    /// keeps or removes `out`. Returns the session that optimised it too, on `threads`:
    /// it can serve (a whole session, owning its weights) while the version's own
    /// sessions are built from the bytes. Blocking.
    pub(crate) fn optimize(
        env: &Environment,
        path: &Path,
        onnx: &[u8],
        out: &Path,
        threads: Threads,
    ) -> Result<(OptimizedModel, Engine), ModelError> {
        let open = |message: String| ModelError::Open { path: path.to_path_buf(), message };
        let builder = Session::builder(env)
            .and_then(|b| Ok(b.with_optimization_level(GraphOptimizationLevel::All)?))
            .and_then(|b| Ok(b.with_config_entry("session.save_model_format", "ORT")?))
            .and_then(|b| Ok(b.with_optimized_model_path(out)?));
        let session = Engine::commit(builder, path, onnx, threads).map_err(|e| match e {
            ModelError::Open { message, .. } => open(format!("optimising: {message}")),
            e => e,
        })?;
        let bytes = std::fs::read(out).map_err(|e| open(format!("reading the optimised model back: {e}")))?;
        Ok((OptimizedModel::from_bytes(bytes), session))
    }

    /// Bytes `optimize` wrote before (`engine::optimized_cache`).
    pub(crate) fn from_bytes(bytes: Vec<u8>) -> OptimizedModel {
        OptimizedModel { bytes: bytes.into_boxed_slice(), prepacked: PrepackedWeights::new() }
    }

    /// A session whose weights are these bytes, shared with the other sessions built
    /// this way (and the weights ONNX Runtime repacks, where its kernels share them).
    ///
    /// # Safety
    /// The session reads `self`'s bytes for as long as it lives: the caller drops it
    /// before `self` (`engine::runner::Sessions` declares its sessions before its model).
    pub unsafe fn session(&self, env: &Environment, path: &Path, threads: Threads) -> Result<Engine, ModelError> {
        let builder = Session::builder(env)
            .and_then(|b| Ok(b.with_optimization_level(GraphOptimizationLevel::Disable)?))
            .and_then(|b| Ok(b.with_config_entry("session.use_ort_model_bytes_directly", "1")?))
            .and_then(|b| Ok(b.with_config_entry("session.use_ort_model_bytes_for_initializers", "1")?))
            .and_then(|b| Ok(b.with_prepacked_weights(&self.prepacked)?));
        Engine::commit(builder, path, &self.bytes, threads)
    }

    /// The version's only session, owning its weights: ONNX Runtime copies them out of
    /// the bytes and drops each one it repacked, so a weight is held once, in its
    /// kernel's layout, instead of both in the bytes and repacked. (The symmetric int8
    /// convolutions repack without sharing: with the bytes in place an INT8 version held
    /// both.) The bytes are dropped when this returns.
    pub fn into_session(self, env: &Environment, path: &Path, threads: Threads) -> Result<Engine, ModelError> {
        let builder = Session::builder(env)
            .and_then(|b| Ok(b.with_optimization_level(GraphOptimizationLevel::Disable)?))
            .and_then(|b| Ok(b.with_config_entry("session.use_ort_model_bytes_directly", "0")?))
            .and_then(|b| Ok(b.with_config_entry("session.use_ort_model_bytes_for_initializers", "0")?));
        Engine::commit(builder, path, &self.bytes, threads)
    }
}

/// One ONNX Runtime session of one model version. `run` takes `&self` and may be
/// called from several threads at once (`engine::shared_run`): every inference worker
/// runs a version's one worker session.
pub struct Engine {
    session: Session,
    spec: ModelSpec,
    names: RunNames,
}

impl Engine {
    /// A session of the model at `path`, its spec read and checked.
    pub fn load(env: &Environment, path: &Path, threads: Threads) -> Result<Engine, ModelError> {
        let open = |message: String| ModelError::Open { path: path.to_path_buf(), message };
        if !path.is_file() {
            return Err(open("no such file (the README's first command exports the default model)".into()));
        }
        let bytes = std::fs::read(path).map_err(|e| open(e.to_string()))?;
        // Without its scene index and map (kept apart by the repository; not part of a session).
        let (bytes, _) = split_off(&bytes, effloc_confidence::index::KEY_PREFIX).map_err(|e| open(e.to_string()))?;
        let (bytes, _) = split_off(&bytes, effloc_geometry::map::METADATA_KEY).map_err(|e| open(e.to_string()))?;
        Engine::from_bytes(env, path, &bytes, threads)
    }

    /// A session over a model already read into memory (optimised as it loads).
    pub(crate) fn from_bytes(
        env: &Environment,
        path: &Path,
        bytes: &[u8],
        threads: Threads,
    ) -> Result<Engine, ModelError> {
        let builder = Session::builder(env).and_then(|b| Ok(b.with_optimization_level(GraphOptimizationLevel::All)?));
        Engine::commit(builder, path, bytes, threads)
    }

    fn commit(
        builder: ort::Result<ort::session::builder::SessionBuilder>,
        path: &Path,
        bytes: &[u8],
        threads: Threads,
    ) -> Result<Engine, ModelError> {
        let open = |message: String| ModelError::Open { path: path.to_path_buf(), message };
        let builder = builder
            .and_then(|b| Ok(b.with_inter_threads(1)?))
            .and_then(|b| Ok(b.with_inter_op_spinning(false)?))
            // Activations from the arena every session shares (runtime::init), not one
            // arena per session that each keeps its high-water mark.
            .and_then(|b| Ok(b.with_env_allocators()?));
        let builder = match threads {
            Threads::Shared => builder,
            Threads::Own { intra_threads, spinning } => builder
                .and_then(|b| Ok(b.with_independent_thread_pool()?))
                .and_then(|b| Ok(b.with_intra_threads(intra_threads)?))
                .and_then(|b| Ok(b.with_intra_op_spinning(spinning)?)),
        };
        let session = builder.and_then(|mut b| b.commit_from_memory(bytes)).map_err(|e| open(e.to_string()))?;
        let spec = ModelSpec::from_session(path, &session)?;
        let mut outputs = vec![spec.output_name.as_str()];
        outputs.extend(spec.descriptor.as_ref().map(|(name, _)| name.as_str()));
        let names = RunNames::new(&spec.input_name, &outputs)
            .map_err(|problem| ModelError::NotEffLoc { path: path.to_path_buf(), problem })?;
        Ok(Engine { session, spec, names })
    }

    /// What the file says of the model.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// Runs `batch` images laid out contiguously in `input` (NCHW); returns one raw
    /// output per image. Safe to call from several threads at once.
    pub fn run(&self, input: &[f32], batch: usize) -> Result<Vec<RawOutput>, EngineError> {
        let s = self.spec.input_size as usize;
        debug_assert_eq!(input.len(), batch * self.spec.image_len());
        let tensor =
            TensorRef::from_array_view(([batch, 3, s, s], input)).map_err(|e| EngineError::Run(e.to_string()))?;
        let mut outputs = shared_run::run(&self.session, &self.names, &tensor).map_err(EngineError::Run)?.into_iter();
        let values = outputs.next().unwrap_or_default();
        if values.len() != batch * OUTPUT_WIDTH {
            return Err(EngineError::OutputShape { got: values.len(), batch, expected: batch * OUTPUT_WIDTH });
        }
        let descriptors = match &self.spec.descriptor {
            None => None,
            Some((_, width)) => {
                let d = outputs.next().unwrap_or_default();
                if d.len() != batch * width {
                    return Err(EngineError::OutputShape { got: d.len(), batch, expected: batch * width });
                }
                Some((d, *width))
            }
        };
        let poses = values.chunks_exact(OUTPUT_WIDTH).map(|row| std::array::from_fn(|i| row[i]));
        Ok(match &descriptors {
            Some((d, width)) => {
                poses.zip(d.chunks_exact(*width)).map(|(pose, d)| RawOutput { pose, descriptor: d.to_vec() }).collect()
            }
            None => poses.map(|pose| RawOutput { pose, descriptor: Vec::new() }).collect(),
        })
    }
}

impl Engine {
    /// Runs each batch size `runs` times on a blank image, so the first real request
    /// does not pay for ONNX Runtime's lazy initialisation.
    pub fn warm_up(&self, batch_sizes: &[usize], runs: usize) -> Result<(), EngineError> {
        let largest = batch_sizes.iter().copied().max().unwrap_or(1);
        let input = vec![0f32; largest * self.spec.image_len()];
        for &batch in batch_sizes {
            for _ in 0..runs {
                self.run(&input[..batch * self.spec.image_len()], batch)?;
            }
        }
        Ok(())
    }
}

/// Hex digits of the SHA-256 kept as a version's name: unique enough to tell files apart.
const VERSION_DIGITS: usize = 12;

/// The version name of a model file's bytes: the first hex digits of their SHA-256
/// (what `/v1/models`, the answers and the metrics call a version).
pub fn version_of(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    let digest = Sha256::digest(bytes);
    digest.iter().map(|b| format!("{b:02x}")).collect::<String>()[..VERSION_DIGITS].to_string()
}

/// Who a model list is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Audience {
    /// A client of the public port: what it needs to send frames.
    Public,
    /// The operator (`--admin-addr`, or the admin token): also files, load errors and
    /// metadata.
    Operator,
}

const BATCH: &str = "batch";
const FLOAT32: &str = "float32";

/// A model as the model lists and `effloc inspect` describe it, decided once:
/// HTTP's `GET /v1/models` serializes it inside each scene's entry, gRPC's
/// `ModelInfo` renames it.
#[derive(Debug, Clone, Serialize)]
pub struct ModelDescription {
    /// `effloc.name`.
    pub name: String,
    /// The network variant.
    pub variant: String,
    /// The scene its metadata names (the scene it serves); a scene's entry names it
    /// once, beside the description, so it is not serialized here.
    #[serde(skip)]
    pub scene: String,
    /// False for seeded random weights.
    pub trained: bool,
    /// `fp32` or `int8`.
    pub precision: String,
    /// The network's input.
    pub input: InputDescription,
    /// What a frame goes through before it.
    pub preprocessing: PreprocessingDescription,
    /// The operator's part; `None` on the public port.
    #[serde(flatten)]
    pub internals: Option<ModelInternals>,
}

/// The network's input, `[batch, 3, size, size]`; its name and type are the operator's.
#[derive(Debug, Clone, Serialize)]
pub struct InputDescription {
    /// The tensor's name (the operator's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Its side, serialized as the shape `[batch, 3, size, size]`.
    #[serde(rename = "shape", serialize_with = "image_batch_shape")]
    pub size: u32,
    /// Its element type (the operator's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dtype: Option<&'static str>,
}

fn image_batch_shape<S: serde::Serializer>(size: &u32, serializer: S) -> Result<S::Ok, S::Error> {
    let shape: [serde_json::Value; 4] = [BATCH.into(), 3.into(), (*size).into(), (*size).into()];
    shape.serialize(serializer)
}

/// What a client does to a frame before the network sees it, when it sends tensors'
/// worth of pixels (the service does the same to the images it is sent).
#[derive(Debug, Clone, Serialize)]
pub struct PreprocessingDescription {
    /// Shorter side resized to this, then centre-cropped to `crop`.
    pub resize: u32,
    /// The centre crop's side.
    pub crop: u32,
    /// The resize's filter.
    pub interpolation: String,
    /// Per-channel mean subtracted from the [0, 1] pixels.
    pub mean: [f32; 3],
    /// Per-channel standard deviation they are divided by.
    pub std: [f32; 3],
}

/// The model's signature beyond its input, its translation statistics and its
/// metadata: the operator's.
#[derive(Debug, Clone, Serialize)]
pub struct ModelInternals {
    /// The pose output.
    pub output: TensorDescription,
    /// `null` for an export without a scene index's descriptor.
    pub descriptor: Option<TensorDescription>,
    /// The training set's position statistics.
    pub translation: TranslationStats,
    /// The file's `effloc.*` metadata.
    pub metadata: BTreeMap<String, String>,
}

/// One output of the network.
#[derive(Debug, Clone, Serialize)]
pub struct TensorDescription {
    /// The tensor's name.
    pub name: String,
    /// `batch` then its widths.
    pub shape: Vec<serde_json::Value>,
    /// Its element type.
    pub dtype: &'static str,
    /// How the pose output's six numbers are laid out.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layout: Option<String>,
}
