//! The front ends: HTTP (axum, openapi.yaml) and gRPC (tonic, proto/effloc.proto),
//! both over the same [`crate::service::AppState`].

pub mod auth;
pub mod connections;
pub mod grpc;
pub mod http;
pub mod upload_rate;
