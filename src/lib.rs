//! EffLoc camera relocalization service.
//!
//! The data path, one crate per stage (`crates/`): a request reaches [`api`] (HTTP or
//! gRPC, `effloc-api`); [`service`] (`effloc-service`) admits it at its front door,
//! routes it to its scene's model version in [`scenes::repository`] (`effloc-scenes`),
//! decodes and preprocesses it with [`image`] (`effloc-image`), and queues the tensor on
//! [`engine::batcher`] (`effloc-engine`), whose workers run ONNX Runtime sessions; the
//! raw `[t_norm, log q]` becomes a [`pose`], with its [`confidence`]
//! (`effloc-confidence`), refined against the scene's map with [`geometry`]
//! (`effloc-geometry`). `effloc-core` is below them all ([`metrics`], [`memory`],
//! [`pose`], [`onnx_metadata`]).
//!
//! Each crate depends only on the crates below it, so the compiler refuses an upward
//! import: api -> service -> scenes -> engine -> {confidence -> geometry, image} -> core.
//! This crate is the top: the command line, the server's start and stop, the tools
//! (`bench`, `harness`, `map_commands`); the stages are re-exported under their old
//! paths (`effloc::scenes::repository`, ...).
//!
//! The command line's types (`cli`) are documented too: their doc comments are what
//! `--help` prints, so a change to one is a change to the help.

#![warn(missing_docs)]

pub use effloc_api as api;
pub use effloc_confidence as confidence;
pub use effloc_core::{memory, metrics, onnx_metadata, pose};
pub use effloc_engine as engine;
pub use effloc_geometry as geometry;
pub use effloc_image as image;
pub use effloc_scenes as scenes;
pub use effloc_service as service;
pub use effloc_service::{fair_gate, refinement};

pub mod bench;
pub mod cli;
pub mod harness;
pub mod map_commands;
pub mod probe;
pub mod server;
