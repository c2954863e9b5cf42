//! The scenes a service holds: every model file of the folder by scene, which of them
//! are resident, and how a file's change becomes a new version. Above the engine (which
//! runs one version) and the image pipeline (which prepares its frames); below the
//! service, which routes each request here.

#![warn(missing_docs)]

pub mod load_pacing;
pub mod names;
pub mod repository;
pub mod residency;
