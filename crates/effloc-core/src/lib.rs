//! What every layer of effloc stands on: the metrics ([`metrics`]), the byte budget and
//! the process's memory ([`memory`]), poses ([`pose`]) and the ONNX file's metadata
//! ([`onnx_metadata`]). It imports no other part of effloc.

#![warn(missing_docs)]

pub mod memory;
pub mod metrics;
pub mod onnx_metadata;
pub mod pose;
