//! EffLoc camera relocalization service.
//!
//! Data flows one way, one module per arrow: bytes -> [`preprocess`] -> batch tensor
//! slot -> [`batcher`] -> [`model::Engine`] (ONNX Runtime) -> raw `[t_norm, log q]`
//! -> [`pose`]. [`service`] ties the pipeline together for the two front ends,
//! [`http`] and [`grpc`]; [`server`] starts and stops them.

pub mod batcher;
pub mod bench;
pub mod cli;
pub mod decode;
pub mod grpc;
pub mod http;
pub mod metrics;
pub mod model;
pub mod pose;
pub mod preprocess;
pub mod resample;
pub mod runtime;
pub mod server;
pub mod service;
