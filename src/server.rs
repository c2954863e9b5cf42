//! Start-up and shutdown: load and check every model before binding (a bad model
//! fails fast), serve at once (live), warm up in the background (then ready), watch
//! the model files (poll and SIGHUP), and on SIGTERM / Ctrl-C stop accepting, finish
//! what was accepted, and return.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use hyper_util::service::TowerToHyperService;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::api::auth::BearerToken;
use crate::api::connections::{self, ConnectionLimits, Http2Limits, Protocols};
use crate::api::peer_uploads::PeerLimits;
use crate::api::state::{AccessTokens, AppState};
use crate::api::upload_rate::UploadRate;
use crate::api::{grpc, http};
use crate::cli::{EngineArgs, ExifOrientation, JpegDecoding, PoseSource, RefineDefault, ServeArgs};
use crate::engine::batcher::BatchConfig;
use crate::engine::optimized_cache::{self, OptimizedCache};
use crate::engine::runtime;
use crate::image::decode::ImageLimits;
use crate::memory;
use crate::metrics::Metrics;
use crate::scenes::load_pacing::LoadPacing;
use crate::scenes::repository::{LoadSettings, Repository, Source};
use crate::service::{RefineConfig, Relocalizer, ServiceConfig};

/// Checks the flags and loads every scene (sessions built, not warmed). Blocking.
pub fn open_repository(
    args: &EngineArgs,
    warmup_runs: usize,
    metrics: Arc<Metrics>,
) -> anyhow::Result<Arc<Repository>> {
    anyhow::ensure!(args.inference_workers >= 1, "--inference-workers must be at least 1");
    anyhow::ensure!(args.intra_threads >= 1, "--intra-threads must be at least 1");
    anyhow::ensure!(args.max_batch >= 1, "--max-batch must be at least 1");
    anyhow::ensure!(args.queue_capacity >= 1, "--queue-capacity must be at least 1");
    anyhow::ensure!(args.max_concurrent_loads != Some(0), "--max-concurrent-loads must be at least 1");
    let (env, library) = runtime::init(args.runtime.onnxruntime_lib.as_deref(), args.shared_pool())?;
    tracing::debug!(library = %library.display(), "ONNX Runtime loaded");
    let source = match &args.models {
        Some(folder) => Source::Directory(folder.clone()),
        None => Source::File(args.model.clone()),
    };
    let settings = LoadSettings {
        inference_workers: args.inference_workers,
        intra_threads: args.intra_threads,
        lone_request_threads: args.lone_threads(),
        spinning: args.spinning,
        max_batch: args.max_batch,
        warmup_runs,
        queue_capacity: args.queue_capacity,
        limits: ImageLimits { max_pixels: args.max_pixels, min_side: args.min_image_side },
        dct_scaling: args.jpeg_decoding == JpegDecoding::DctScaled || args.dct_scaling,
        apply_exif_orientation: args.exif_orientation == ExifOrientation::Apply,
        max_model_bytes: args.max_model_bytes,
        max_resident_bytes: args.max_resident_bytes.unwrap_or_else(memory::default_resident_cap),
        preload: args.preload.into(),
        optimized_cache: optimized_cache(args),
        max_concurrent_loads: args
            .max_concurrent_loads
            .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
        cold_load_pacing: LoadPacing::per_minute(args.max_cold_loads_per_minute),
    };
    Ok(Arc::new(Repository::open(env, source, settings, args.default_scene.clone(), metrics)?))
}

/// The optimised-model cache the flags ask for; one that cannot be used is a warning
/// (loads then optimise every time), not a reason not to serve.
fn optimized_cache(args: &EngineArgs) -> Option<OptimizedCache> {
    if args.optimized_cache_bytes == 0 {
        return None;
    }
    let dir = args.optimized_cache.clone().unwrap_or_else(optimized_cache::default_dir);
    match OptimizedCache::open(&dir, args.optimized_cache_bytes) {
        Ok(cache) => Some(cache),
        Err(e) => {
            tracing::warn!(error = %e, "no optimised-model cache: every scene load optimises its model");
            None
        }
    }
}

/// The service's settings from the command line's (shared by `serve`, `predict` and
/// the `map` commands' evaluations, so all of them run the same pipeline).
pub fn service_config(args: &EngineArgs) -> ServiceConfig {
    ServiceConfig {
        batch: BatchConfig { max_batch: args.max_batch, max_delay: Duration::from_millis(args.max_delay_ms) },
        inference_workers: args.inference_workers,
        preprocess_workers: args.preprocess_workers,
        request_timeout: Duration::from_millis(args.request_timeout_ms),
        memory_budget: args.max_inflight_bytes.unwrap_or_else(memory::default_budget),
        refuse_out_of_scene: args.refuse_out_of_scene,
        fused_pose: args.pose == PoseSource::Fused,
        refine: RefineConfig {
            workers: args.refine.refine_workers,
            params: args.refine.params(),
            default_on: args.refine.refine == RefineDefault::On,
            limits: ImageLimits { max_pixels: args.max_pixels, min_side: args.min_image_side },
            alone_threads: args
                .refine
                .refine_alone_threads
                .unwrap_or_else(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)),
        },
    }
}

/// How long a body may take to get going before --min-upload-rate applies (a
/// connection's first round trips, a phone waking its radio).
const UPLOAD_GRACE: Duration = Duration::from_secs(1);

/// HTTP/2 header lists larger than this are refused (gRPC metadata and HTTP headers
/// here are a few hundred bytes; hyper's own default is 16 MiB).
const MAX_HEADER_LIST_BYTES: u32 = 16 << 10;

/// The HTTP listeners' limits and the gRPC listener's.
fn connection_limits(args: &ServeArgs) -> (ConnectionLimits, ConnectionLimits) {
    let ms = Duration::from_millis;
    let http2 = Http2Limits {
        max_concurrent_streams: args.http2_max_concurrent_streams.max(1),
        max_header_list_size: MAX_HEADER_LIST_BYTES,
        keep_alive_interval: ms(args.http2_keepalive_interval_ms),
        keep_alive_timeout: ms(args.http2_keepalive_timeout_ms),
    };
    let http = ConnectionLimits {
        max_connections: args.max_connections,
        header_timeout: ms(args.header_timeout_ms),
        idle_timeout: ms(args.header_timeout_ms),
        max_age: None,
        max_age_grace: Duration::ZERO,
        send_timeout: ms(args.send_timeout_ms),
        http2,
    };
    let grpc = ConnectionLimits {
        idle_timeout: ms(args.grpc_idle_timeout_ms),
        max_age: (args.grpc_max_connection_age_ms > 0).then(|| ms(args.grpc_max_connection_age_ms)),
        max_age_grace: ms(args.grpc_max_connection_age_grace_ms),
        ..http
    };
    (http, grpc)
}

fn http_service(router: axum::Router) -> TowerToHyperService<axum::Router> {
    TowerToHyperService::new(router)
}

fn read_tokens(args: &ServeArgs) -> anyhow::Result<AccessTokens> {
    let read = |path: &Option<std::path::PathBuf>| path.as_deref().map(BearerToken::read).transpose();
    Ok(AccessTokens { admin: read(&args.admin_token_file)?, api: read(&args.api_token_file)? })
}

/// `effloc serve`: opens the scenes, warms them up, serves HTTP and gRPC until a
/// signal, then drains (every request accepted is answered).
pub async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let metrics = Arc::new(Metrics::new());
    let tokens = read_tokens(&args)?;
    let (engine, runs, repo_metrics) = (args.engine.clone(), args.warmup_runs, metrics.clone());
    let repository = tokio::task::spawn_blocking(move || open_repository(&engine, runs, repo_metrics)).await??;
    tracing::info!(scenes = ?repository.scene_names(), default_scene = repository.default_scene().as_deref().unwrap_or("none"),
                   workers = args.engine.inference_workers, "models loaded");
    let service = Arc::new(Relocalizer::start(repository.clone(), service_config(&args.engine), metrics.clone()));
    let timeout = Duration::from_millis(args.engine.request_timeout_ms);
    let upload_rate = UploadRate { min_bytes_per_sec: args.min_upload_rate, grace: UPLOAD_GRACE };
    // By default a client address may have a quarter of the byte budget arriving: a
    // few slow clients cannot hold all of it.
    let peer_bytes = args.max_upload_bytes_per_peer.unwrap_or(service.budget().total() as u64 / 4);
    let peer_limits = PeerLimits { uploads: args.max_uploads_per_peer, bytes: peer_bytes };
    let state =
        Arc::new(AppState::new(service, metrics, args.max_body_bytes, timeout, upload_rate, peer_limits, tokens));

    let http_listener =
        TcpListener::bind(args.addr).await.with_context(|| format!("cannot listen on {}", args.addr))?;
    let grpc_listener =
        TcpListener::bind(args.grpc_addr).await.with_context(|| format!("cannot listen on {}", args.grpc_addr))?;
    let admin_listener = match args.admin_addr {
        Some(addr) => Some(TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?),
        None => None,
    };
    let admin_addr = admin_listener.as_ref().map(|l| l.local_addr()).transpose()?;
    tracing::info!(http_addr = %http_listener.local_addr()?, grpc_addr = %grpc_listener.local_addr()?,
                   admin_addr = admin_addr.map(|a| a.to_string()), api_token = state.api_token.is_some(),
                   admin_token = state.admin_token.is_some(),
                   memory_budget_mib = state.running_service().budget().total() >> 20, "listening");
    if admin_addr.is_none() && state.admin_token.is_none() {
        tracing::warn!(
            "/metrics is served on the public port to anyone (no --admin-addr, no --admin-token-file); \
                        give --admin-addr to move it and the operator's model list to a port of their own"
        );
    }

    let stop = CancellationToken::new();
    tokio::spawn(watch_signals(stop.clone(), state.clone()));
    tokio::spawn(warm_up(state.clone()));
    if args.poll_interval_ms > 0 {
        tokio::spawn(poll_models(state.clone(), Duration::from_millis(args.poll_interval_ms), stop.clone()));
    }

    let (http_limits, grpc_limits) = connection_limits(&args);
    let public = http::router(state.clone(), admin_listener.is_some());
    let closes = |listener: &'static str| -> connections::CloseCounter {
        let metrics = state.metrics.clone();
        Arc::new(move |why: connections::Closed| metrics.connection_closed(listener, why.label()))
    };
    let http_server = connections::serve(
        http_listener,
        http_service(public),
        Protocols::Http1AndH2c,
        http_limits,
        closes("http"),
        stop.clone(),
    );
    let admin_server = async {
        match admin_listener {
            Some(listener) => {
                let admin = http_service(http::admin_router(state.clone()));
                connections::serve(listener, admin, Protocols::Http1AndH2c, http_limits, closes("admin"), stop.clone())
                    .await
            }
            None => Ok(()),
        }
    };
    let grpc_server = grpc::serve(grpc_listener, state.clone(), grpc_limits, args.grpc_reflection, stop.clone());
    let (http_result, admin_result, grpc_result) = tokio::join!(http_server, admin_server, grpc_server);
    http_result.context("HTTP server failed")?;
    admin_result.context("admin HTTP server failed")?;
    grpc_result.context("gRPC server failed")?;

    // Both front ends have answered everything they accepted; drain the batcher.
    let service = state.running_service().clone();
    tokio::task::spawn_blocking(move || service.shutdown()).await?;
    tracing::info!("shut down cleanly");
    Ok(())
}

async fn warm_up(state: Arc<AppState>) {
    let started = Instant::now();
    let repository = state.repository().clone();
    if let Err(error) = tokio::task::spawn_blocking(move || repository.warm_up()).await {
        tracing::error!(%error, "warm-up task failed");
    }
    state.refresh_readiness();
    tracing::info!(
        elapsed_ms = started.elapsed().as_millis() as u64,
        ready = state.readiness() == crate::api::state::Readiness::Ready,
        "warm-up done"
    );
}

/// Re-reads the model files, then readiness (a scene may have come or gone).
pub(crate) async fn sync_models(state: &AppState) {
    state.repository().sync().await;
    state.refresh_readiness();
}

async fn poll_models(state: Arc<AppState>, interval: Duration, stop: CancellationToken) {
    loop {
        tokio::select! {
            _ = tokio::time::sleep(interval) => sync_models(&state).await,
            _ = stop.cancelled() => return,
        }
    }
}

async fn watch_signals(stop: CancellationToken, state: Arc<AppState>) {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    let terminate = async {
        use tokio::signal::unix::{signal, SignalKind};
        let (mut terminate, mut hangup) = match (signal(SignalKind::terminate()), signal(SignalKind::hangup())) {
            (Ok(terminate), Ok(hangup)) => (terminate, hangup),
            (Err(error), _) | (_, Err(error)) => {
                tracing::error!(%error, "cannot watch SIGTERM and SIGHUP");
                return std::future::pending::<()>().await;
            }
        };
        loop {
            tokio::select! {
                _ = terminate.recv() => return,
                _ = hangup.recv() => {
                    tracing::info!("SIGHUP: re-reading the model files");
                    let state = state.clone();
                    tokio::spawn(async move { sync_models(&state).await });
                }
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("Ctrl-C: finishing accepted requests, then exiting"),
        _ = terminate => tracing::info!("SIGTERM: finishing accepted requests, then exiting"),
    }
    state.begin_shutdown();
    stop.cancel();
}
