//! What both front ends share per process: the service, the metrics, the limits a
//! request is held to, the access tokens, and readiness (live from the start; ready once
//! the repository's default scene, or every scene, is warm).

use std::sync::Arc;
use std::time::Duration;

use serde::Serialize;
use tokio::sync::watch;

use crate::auth::BearerToken;
use crate::peer_uploads::{PeerAddr, PeerLimits, PeerUploads, UploadPlace};
use crate::upload_rate::UploadRate;
use effloc_core::metrics::Metrics;
use effloc_scenes::repository::Repository;
use effloc_service::{Relocalizer, ServiceError};

/// Who may call what: the admin routes' token and the relocalization API's.
#[derive(Debug, Clone, Default)]
pub struct AccessTokens {
    /// `--admin-token-file`'s: the admin routes and the operator's model list.
    pub admin: Option<BearerToken>,
    /// `--api-token-file`'s: relocalization and the public model list.
    pub api: Option<BearerToken>,
}

/// What both front ends share: the service, the metrics, the limits, readiness.
/// Live from the start; ready once the repository's default scene (or every scene)
/// is warm.
pub struct AppState {
    /// Every series the server exports.
    pub metrics: Arc<Metrics>,
    /// `--max-body-bytes`: the largest image either protocol takes.
    pub max_body_bytes: usize,
    /// Also bounds how long a client may take to send its image.
    pub request_timeout: Duration,
    /// The rate an HTTP body must keep up with once its bytes are reserved.
    pub upload_rate: UploadRate,
    /// Uploads each peer address may have arriving at once (both protocols).
    pub(crate) peer_uploads: Arc<PeerUploads>,
    /// Bearer token of the admin routes; `None`: they are disabled.
    pub admin_token: Option<BearerToken>,
    /// Bearer token of the relocalization API; `None`: open.
    pub api_token: Option<BearerToken>,
    service: Arc<Relocalizer>,
    readiness: watch::Sender<Readiness>,
}

/// What `/readyz` and gRPC health say.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Readiness {
    /// Start-up's scenes are loading or warming up.
    WarmingUp,
    /// Taking traffic.
    Ready,
    /// SIGTERM received: finishing what was accepted.
    ShuttingDown,
}

impl AppState {
    /// Warming up until `refresh_readiness` finds the repository ready.
    pub fn new(
        service: Arc<Relocalizer>,
        metrics: Arc<Metrics>,
        max_body_bytes: usize,
        request_timeout: Duration,
        upload_rate: UploadRate,
        peer_limits: PeerLimits,
        tokens: AccessTokens,
    ) -> AppState {
        metrics.set_ready(false);
        let (readiness, _) = watch::channel(Readiness::WarmingUp);
        let AccessTokens { admin: admin_token, api: api_token } = tokens;
        let peer_uploads = PeerUploads::new(peer_limits);
        AppState {
            metrics,
            max_body_bytes,
            request_timeout,
            upload_rate,
            peer_uploads,
            admin_token,
            api_token,
            service,
            readiness,
        }
    }

    /// A place for one more upload from `peer` (a request's `PeerAddr`; a request
    /// without one, from a test harness, is not bounded), or the refusal.
    pub(crate) fn start_upload(&self, peer: Option<PeerAddr>) -> Result<Option<UploadPlace>, ServiceError> {
        let Some(PeerAddr(peer)) = peer else { return Ok(None) };
        self.peer_uploads.try_start(peer).map(Some).map_err(ServiceError::from)
    }

    /// Re-reads the repository's readiness (after warm-up, and after every reload).
    pub fn refresh_readiness(&self) {
        let ready = self.service.repository().is_ready();
        let changed = self.readiness.send_if_modified(|r| {
            let next = match *r {
                Readiness::ShuttingDown => Readiness::ShuttingDown,
                _ if ready => Readiness::Ready,
                _ => Readiness::WarmingUp,
            };
            let changed = next != *r;
            *r = next;
            changed
        });
        if changed {
            self.metrics.set_ready(self.readiness() == Readiness::Ready);
        }
    }

    /// From now on new requests are refused and probes say so; accepted ones finish.
    pub fn begin_shutdown(&self) {
        self.readiness.send_replace(Readiness::ShuttingDown);
        self.metrics.set_ready(false);
    }

    /// Readiness now.
    pub fn readiness(&self) -> Readiness {
        *self.readiness.borrow()
    }

    /// Follows readiness changes (the gRPC health service does).
    pub(crate) fn watch_readiness(&self) -> watch::Receiver<Readiness> {
        self.readiness.subscribe()
    }

    /// The service, unless shutting down. Each scene says itself whether it is ready.
    pub fn service(&self) -> Result<&Arc<Relocalizer>, ServiceError> {
        match self.readiness() {
            Readiness::ShuttingDown => Err(ServiceError::ShuttingDown),
            _ => Ok(&self.service),
        }
    }

    /// The service whatever the readiness (listing models, draining at shutdown).
    pub fn running_service(&self) -> &Arc<Relocalizer> {
        &self.service
    }

    /// The scenes the service routes to.
    pub fn repository(&self) -> &Arc<Repository> {
        self.service.repository()
    }
}
