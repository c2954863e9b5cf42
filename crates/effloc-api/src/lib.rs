//! The front ends: HTTP (axum, openapi.yaml) and gRPC (tonic, proto/effloc.proto),
//! both over the same [`state::AppState`].

#![warn(missing_docs)]

pub mod auth;
pub mod connections;
pub mod grpc;
mod grpc_budget;
mod grpc_metrics;
pub mod http;
pub mod peer_uploads;
mod scene_header;
pub mod state;
pub mod upload_rate;
