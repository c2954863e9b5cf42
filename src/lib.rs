//! EffLoc camera relocalization service.
//!
//! The data path, one folder per stage: a request reaches [`api`] (HTTP or gRPC);
//! [`service`] routes it to its scene's model version in [`engine::repository`],
//! decodes and preprocesses it with [`image`], and queues the tensor on
//! [`engine::batcher`], whose workers run [`engine::model`] sessions (ONNX Runtime);
//! the raw `[t_norm, log q]` becomes a [`pose`]. [`server`] starts and stops it all.

pub mod api;
pub mod bench;
pub mod cli;
pub mod confidence;
pub mod engine;
pub mod fair_gate;
pub mod harness;
pub mod image;
pub mod memory;
pub mod metrics;
pub mod pose;
pub mod server;
pub mod service;
