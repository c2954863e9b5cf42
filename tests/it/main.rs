//! The integration tests, one binary (one build, one link): real `effloc serve`
//! processes on ephemeral loopback ports, real sockets and clients, real ONNX Runtime.
//! `cargo test --test it scenes::` runs one module's tests.

mod common;
mod reference;

mod access;
mod candle_reference;
mod confidence;
mod connections;
mod fuzz_replay;
mod grpc_api;
mod http_api;
mod images;
mod memory;
mod refinement;
mod scenes;
