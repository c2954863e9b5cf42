//! Start-up and shutdown: load and check the model before binding (a bad model
//! fails fast), serve at once (live), warm up in the background (then ready), and on
//! SIGTERM / Ctrl-C stop accepting, finish what was accepted, and return.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

use crate::batcher::BatchConfig;
use crate::cli::{EngineArgs, JpegDecoding, ServeArgs};
use crate::decode::ImageLimits;
use crate::metrics::Metrics;
use crate::model::{Engine, EngineOptions, Engines};
use crate::service::{AppState, Relocalizer, ServiceConfig};
use crate::{grpc, http, runtime};

/// Loads one engine per inference worker, and the lone-request engine.
pub fn load_engines(args: &EngineArgs) -> anyhow::Result<Engines> {
    anyhow::ensure!(args.inference_workers >= 1, "--inference-workers must be at least 1");
    anyhow::ensure!(args.intra_threads >= 1, "--intra-threads must be at least 1");
    anyhow::ensure!(args.max_batch >= 1, "--max-batch must be at least 1");
    anyhow::ensure!(args.queue_capacity >= 1, "--queue-capacity must be at least 1");
    let (env, library) = runtime::init(args.runtime.onnxruntime_lib.as_deref())?;
    tracing::debug!(library = %library.display(), "ONNX Runtime loaded");
    let options = EngineOptions { intra_threads: args.intra_threads, spinning: args.spinning };
    let workers =
        (0..args.inference_workers).map(|_| Engine::load(&env, &args.model, options)).collect::<Result<Vec<_>, _>>()?;
    let lone_threads = args.lone_request_threads.unwrap_or(args.inference_workers * args.intra_threads);
    let lone = (lone_threads > args.intra_threads)
        .then(|| {
            let options = EngineOptions { intra_threads: lone_threads, ..options };
            Engine::load(&env, &args.model, options)
        })
        .transpose()?;
    Ok(Engines { workers, lone })
}

pub fn service_config(args: &EngineArgs) -> ServiceConfig {
    ServiceConfig {
        batch: BatchConfig { max_batch: args.max_batch, max_delay: Duration::from_millis(args.max_delay_ms) },
        queue_capacity: args.queue_capacity,
        preprocess_workers: args.preprocess_workers,
        request_timeout: Duration::from_millis(args.request_timeout_ms),
        limits: ImageLimits { max_pixels: args.max_pixels, min_side: args.min_image_side },
        dct_scaling: args.jpeg_decoding == JpegDecoding::DctScaled || args.dct_scaling,
    }
}

pub async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let engines = load_engines(&args.engine)?;
    let spec = Arc::new(engines.spec().clone());
    tracing::info!(model = %spec.path.display(), name = %spec.name, variant = %spec.variant, scene = %spec.scene,
                   trained = spec.trained, precision = %spec.precision, input_size = spec.input_size,
                   workers = engines.workers.len(), lone_request_session = engines.lone.is_some(), "model loaded");
    if !spec.trained {
        tracing::warn!(
            "the model is NOT trained (seeded random weights): its poses are meaningless; \
                        export a trained checkpoint with `python -m effloc.export --checkpoint ...`"
        );
    }
    let metrics = Arc::new(Metrics::new());
    let timeout = Duration::from_millis(args.engine.request_timeout_ms);
    let state = Arc::new(AppState::new(spec, metrics.clone(), args.max_body_bytes, timeout));

    let http_listener =
        TcpListener::bind(args.addr).await.with_context(|| format!("cannot listen on {}", args.addr))?;
    let grpc_listener =
        TcpListener::bind(args.grpc_addr).await.with_context(|| format!("cannot listen on {}", args.grpc_addr))?;
    tracing::info!(http_addr = %http_listener.local_addr()?, grpc_addr = %grpc_listener.local_addr()?, "listening");

    let stop = CancellationToken::new();
    tokio::spawn(watch_signals(stop.clone(), state.clone()));
    tokio::spawn(warm_up(engines, args.clone(), metrics, state.clone()));

    let http_server =
        axum::serve(http_listener, http::router(state.clone())).with_graceful_shutdown(stop.clone().cancelled_owned());
    let grpc_server = grpc::serve(grpc_listener, state.clone(), stop.clone());
    let (http_result, grpc_result) = tokio::join!(async { http_server.await }, grpc_server);
    http_result.context("HTTP server failed")?;
    grpc_result.context("gRPC server failed")?;

    // Both front ends have answered everything they accepted; drain the batcher.
    if let Some(service) = state.running_service().cloned() {
        tokio::task::spawn_blocking(move || service.shutdown()).await?;
    }
    tracing::info!("shut down cleanly");
    Ok(())
}

async fn warm_up(mut engines: Engines, args: ServeArgs, metrics: Arc<Metrics>, state: Arc<AppState>) {
    let started = Instant::now();
    let (runs, max_batch) = (args.warmup_runs, args.engine.max_batch);
    let result = tokio::task::spawn_blocking(move || {
        for engine in &mut engines.workers {
            engine.warm_up(&[1, max_batch], runs)?;
        }
        if let Some(lone) = &mut engines.lone {
            lone.warm_up(&[1], runs)?;
        }
        Ok::<_, anyhow::Error>(engines)
    })
    .await;
    match result {
        Ok(Ok(engines)) => {
            let service = Relocalizer::start(engines, state.spec.clone(), service_config(&args.engine), metrics);
            state.set_ready(Arc::new(service));
            tracing::info!(elapsed_ms = started.elapsed().as_millis() as u64, "warm-up done: ready");
        }
        Ok(Err(error)) => {
            tracing::error!(error = %format!("{error:#}"), "warm-up inference failed: the server stays not ready")
        }
        Err(error) => tracing::error!(%error, "warm-up task failed: the server stays not ready"),
    }
}

async fn watch_signals(stop: CancellationToken, state: Arc<AppState>) {
    let ctrl_c = tokio::signal::ctrl_c();
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut signal) => {
                signal.recv().await;
            }
            Err(error) => {
                tracing::error!(%error, "cannot watch SIGTERM");
                std::future::pending::<()>().await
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
