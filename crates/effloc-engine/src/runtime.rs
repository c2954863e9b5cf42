//! Finds the ONNX Runtime shared library and initialises `ort` from it.
//!
//! `ort` is built with `load-dynamic`: the library is loaded at run time, so the
//! build downloads nothing. ort panics when handed a path that does not exist, so
//! every candidate is checked here first and a missing library becomes an error that
//! says which paths were tried and what to run.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use ort::environment::{Environment, GlobalThreadPoolOptions};

use crate::shared_run::register_shared_arena;

/// Environment variable ort itself honours; we honour it too, before the defaults.
pub(crate) const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";
const LIBRARY_NAME: &str = "libonnxruntime.so";

/// Why ONNX Runtime's library cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// In none of the places looked in.
    #[error(
        "ONNX Runtime library not found (tried: {}); run scripts/fetch-onnxruntime.sh \
         or pass --onnxruntime-lib / set ORT_DYLIB_PATH",
        .searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    NotFound {
        /// Where it was looked for.
        searched: Vec<PathBuf>,
    },
    /// Found, but it does not load (another version, another architecture).
    #[error("cannot load ONNX Runtime from {path}: {message}")]
    Load {
        /// The library.
        path: PathBuf,
        /// The loader's words.
        message: String,
    },
}

/// Candidate locations, in order: the explicit path, `$ORT_DYLIB_PATH`,
/// `./.cache/onnxruntime/` (where scripts/fetch-onnxruntime.sh puts it), then next to
/// the executable and in `../lib` beside it (the container layout).
pub(crate) fn candidates(explicit: Option<&Path>) -> Vec<PathBuf> {
    let mut paths = Vec::new();
    if let Some(path) = explicit {
        paths.push(path.to_path_buf());
        return paths;
    }
    if let Some(path) = std::env::var_os(ORT_DYLIB_ENV).filter(|p| !p.is_empty()) {
        paths.push(PathBuf::from(path));
        return paths;
    }
    paths.push(PathBuf::from(".cache/onnxruntime").join(LIBRARY_NAME));
    if let Some(dir) = std::env::current_exe().ok().and_then(|exe| exe.parent().map(Path::to_path_buf)) {
        paths.push(dir.join(LIBRARY_NAME));
        paths.push(dir.join("../lib").join(LIBRARY_NAME));
        // target/{debug,release}/effloc in a checkout: the repository's cache folder.
        paths.push(dir.join("../../.cache/onnxruntime").join(LIBRARY_NAME));
    }
    paths
}

/// The ONNX Runtime library: `explicit` (`--onnxruntime-lib`), `ORT_DYLIB_PATH`, or the
/// copy setup fetched.
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf, RuntimeError> {
    let searched = candidates(explicit);
    searched.iter().find(|p| p.is_file()).cloned().ok_or(RuntimeError::NotFound { searched })
}

/// The intra-op pool that sessions built with `Threads::Shared` share: the
/// lone-request sessions of every scene (one runs at a time, while nothing else does).
#[derive(Debug, Clone, Copy)]
pub struct SharedPool {
    /// Intra-op threads, the caller's included.
    pub intra_threads: usize,
    /// Let idle pool threads spin-wait (on 2 cores they steal JPEG decoding's cores).
    pub spinning: bool,
}

impl Default for SharedPool {
    fn default() -> SharedPool {
        SharedPool { intra_threads: 1, spinning: false }
    }
}

/// Loads the library and builds the ort environment, once per process: ONNX
/// Runtime allows one environment, so later calls share the first one (and its
/// pool). The environment owns that pool and the activation arena every served session
/// shares: a scene then costs its weights, not threads and an arena of its own.
pub fn init(explicit: Option<&Path>, pool: SharedPool) -> Result<(Environment, PathBuf), RuntimeError> {
    static RUNTIME: OnceLock<(Environment, PathBuf)> = OnceLock::new();
    if let Some(ready) = RUNTIME.get() {
        return Ok(ready.clone());
    }
    let path = locate(explicit)?;
    let load_error = |message: String| RuntimeError::Load { path: path.clone(), message };
    // First: everything below calls into the library this names.
    let builder = ort::init_from(&path).map_err(|e| load_error(e.to_string()))?;
    let threads = GlobalThreadPoolOptions::default()
        .with_intra_threads(pool.intra_threads.max(1))
        .and_then(|t| t.with_inter_threads(1))
        .and_then(|t| t.with_spin_control(pool.spinning))
        .map_err(|e| load_error(e.to_string()))?;
    let env =
        builder.with_name("effloc").with_global_thread_pool(threads).build().map_err(|e| load_error(e.to_string()))?;
    register_shared_arena(&env).map_err(load_error)?;
    Ok(RUNTIME.get_or_init(|| (env, path)).clone())
}
