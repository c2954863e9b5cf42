//! EffLoc camera relocalization service.
//!
//! The data path, one folder per stage: a request reaches [`api`] (HTTP or gRPC);
//! [`service`] routes it to its scene's model version in [`scenes::repository`],
//! decodes and preprocesses it with [`image`], and queues the tensor on
//! [`engine::batcher`], whose workers run [`engine::model`] sessions (ONNX Runtime);
//! the raw `[t_norm, log q]` becomes a [`pose`], with its [`confidence`]. [`server`]
//! starts and stops it all.
//!
//! Imports follow the data path and only look down: api -> service -> scenes ->
//! {engine, image} -> {confidence, metrics, pose, memory, onnx_metadata}.

pub mod api;
pub mod bench;
pub mod cli;
pub mod confidence;
pub mod engine;
pub mod fair_gate;
pub mod geometry;
pub mod harness;
pub mod image;
pub mod map_commands;
pub mod memory;
pub mod metrics;
pub mod onnx_metadata;
pub mod pose;
pub mod probe;
pub mod refinement;
pub mod scenes;
pub mod server;
pub mod service;
