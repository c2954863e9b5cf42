use std::io::IsTerminal;
use std::sync::Arc;

use anyhow::Context;
use clap::Parser;
use effloc::cli::{BenchArgs, Cli, Command, InspectArgs, LogFormat, MapCommand, PredictArgs};
use effloc::engine::model::{Audience, Engine, ModelDescription, Threads};
use effloc::engine::runtime::{self, SharedPool};
use effloc::metrics::{Metrics, Protocol};
use effloc::probe::probe;
use effloc::refinement::RefineRequest;
use effloc::service::{Answer, FrameRequest, Relocalizer, Upload};
use effloc::{bench, map_commands, server};
use tracing_subscriber::EnvFilter;

fn init_logging(format: LogFormat) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    // Logs go to stderr: stdout is for `predict` and `inspect` output.
    // Colours only on a terminal: log collectors store the escape codes verbatim.
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().flatten_event(true).init(),
    }
    // A panic (one the decoder catches, or a bug) is a log line like any other, not
    // the default hook's free text in the middle of a JSON log.
    std::panic::set_hook(Box::new(|info| {
        let message = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "(no message)".into());
        let location = info.location().map(|l| format!("{}:{}", l.file(), l.line())).unwrap_or_default();
        tracing::error!(panic = %message, %location, "panicked");
    }));
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Serve(args) => {
            init_logging(args.log_format);
            tokio_runtime().and_then(|rt| rt.block_on(server::serve(args)))
        }
        Command::Predict(args) => {
            init_logging(LogFormat::Text);
            tokio_runtime().and_then(|rt| rt.block_on(predict(args)))
        }
        Command::Inspect(args) => inspect(args),
        Command::Probe(args) => {
            probe(&args.url, std::time::Duration::from_millis(args.timeout_ms)).map_err(anyhow::Error::from)
        }
        Command::Bench(args) => bench(args),
        Command::Map(MapCommand::Build(args)) => map_commands::build(args),
        Command::Map(MapCommand::Attach(args)) => map_commands::attach(args),
        Command::Map(MapCommand::Calibrate(args)) => {
            init_logging(LogFormat::Text);
            tokio_runtime().and_then(|rt| rt.block_on(map_commands::calibrate(args)))
        }
        Command::Map(MapCommand::Evaluate(args)) => {
            init_logging(LogFormat::Text);
            tokio_runtime().and_then(|rt| rt.block_on(map_commands::evaluate(args)))
        }
    };
    if let Err(error) = result {
        // One line, naming the file and the problem: `{:#}` joins the causes.
        eprintln!("effloc: error: {error:#}");
        std::process::exit(1);
    }
}

fn tokio_runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread().enable_all().build().context("cannot start the async runtime")
}

/// What `effloc inspect` prints: the file, its scene and the operator's description.
#[derive(serde::Serialize)]
struct InspectReport<'a> {
    path: &'a std::path::Path,
    scene: &'a str,
    #[serde(flatten)]
    model: ModelDescription,
}

/// One line of `effloc predict`: the image's path, then its answer as HTTP gives it.
#[derive(serde::Serialize)]
struct PredictLine<'a> {
    image: &'a std::path::Path,
    #[serde(flatten)]
    answer: Answer,
}

/// All images go through the service at once, so they batch as a server's would.
async fn predict(args: PredictArgs) -> anyhow::Result<()> {
    let metrics = Arc::new(Metrics::new());
    let engine = args.engine.clone();
    let repo_metrics = metrics.clone();
    let repository = tokio::task::spawn_blocking(move || {
        let repository = server::open_repository(&engine, 1, repo_metrics)?;
        repository.skip_settles_after_start_up();
        repository.warm_up();
        anyhow::Ok(repository)
    })
    .await??;
    let service = Arc::new(Relocalizer::start(repository, server::service_config(&args.engine), metrics));
    let scene: Option<Arc<str>> = args.scene.as_deref().map(Arc::from);
    let tasks: Vec<_> = args
        .images
        .iter()
        .map(|path| {
            let (service, path, scene) = (service.clone(), path.clone(), scene.clone());
            tokio::spawn(async move {
                let bytes = tokio::fs::read(&path).await.with_context(|| format!("cannot read {}", path.display()))?;
                let frame = FrameRequest {
                    protocol: Protocol::Local,
                    scene: scene.as_deref(),
                    refine: RefineRequest::default(),
                };
                let answer = service
                    .serve(frame, Upload::unbudgeted(bytes.into()))
                    .await
                    .result
                    .with_context(|| path.display().to_string())?;
                anyhow::Ok(serde_json::to_string(&PredictLine { image: &path, answer })?)
            })
        })
        .collect();
    let mut failed = None;
    for task in tasks {
        match task.await? {
            Ok(line) => println!("{line}"),
            Err(error) => {
                eprintln!("effloc: error: {error:#}");
                failed = Some(error);
            }
        }
    }
    tokio::task::spawn_blocking(move || service.shutdown()).await?;
    match failed {
        Some(error) => Err(error.context("some images could not be relocalized")),
        None => Ok(()),
    }
}

fn inspect(args: InspectArgs) -> anyhow::Result<()> {
    let (env, _) = runtime::init(args.runtime.onnxruntime_lib.as_deref(), SharedPool::default())?;
    let engine = Engine::load(&env, &args.model, Threads::Shared)?;
    let spec = engine.spec();
    let report = InspectReport { path: &spec.path, scene: &spec.scene, model: spec.description(Audience::Operator) };
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

fn bench(args: BenchArgs) -> anyhow::Result<()> {
    let (env, _) = runtime::init(args.runtime.onnxruntime_lib.as_deref(), SharedPool::default())?;
    let report = bench::run(&env, &args.model, &args.frames)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.markdown());
    }
    Ok(())
}
