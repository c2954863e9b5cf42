//! Inference: the ONNX Runtime library, model files and their sessions, the scene
//! repository that loads and swaps them, and the batcher whose workers run them.

pub mod batch_policy;
pub mod batcher;
pub mod model;
pub mod onnx_metadata;
pub mod optimized_cache;
pub mod repository;
pub mod residency;
pub mod runtime;
pub mod shared_run;
