//! Inference: the ONNX Runtime library, model files and their sessions, each version's
//! optimised model and its on-disk cache, how many sessions a version gets and how it
//! runs on them, and the batcher whose workers run them.

#![warn(missing_docs)]

pub mod batch_policy;
pub mod batcher;
pub mod model;
pub mod optimized_cache;
pub mod runner;
pub mod runtime;
pub mod session_layout;
pub mod shared_run;
