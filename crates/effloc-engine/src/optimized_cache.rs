//! The optimised models of the versions loaded before, kept on local disk so that a
//! version is optimised once: a scene evicted and loaded again, or loaded again after
//! a restart, skips ONNX Runtime's optimisation (most of a load: it builds a whole
//! session to write the optimised graph).
//!
//! An entry is named by what its bytes depend on: the model's bytes, the ONNX Runtime
//! build, and this CPU's instruction sets (the layout ONNX Runtime optimises for, e.g.
//! its NCHWc block width, follows them). So the folder is for one machine's processes:
//! several processes there share it (each entry is written aside and renamed into
//! place), a folder shared by machines would only miss. The folder is this user's
//! alone (created 0700; one that others may write is refused: its files become
//! sessions). Its size is bounded by `max_bytes`, least recently used entries first
//! (`entries_to_remove`, pure).

use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::SystemTime;

use ort::environment::Environment;
use sha2::{Digest, Sha256};

use crate::model::{Engine, ModelError, OptimizedModel, Threads};

/// Suffix of an entry; anything else in the folder is left alone.
const ENTRY_SUFFIX: &str = ".ort";

/// Why `--optimized-cache` cannot be used: the server refuses to start.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// The folder cannot be made, or is another user's or writable by others.
    #[error("{}: cannot use as the optimised-model cache: {message}", .dir.display())]
    Unusable {
        /// The cache folder.
        dir: PathBuf,
        /// What is wrong with it.
        message: String,
    },
}

/// A version's optimised model, as a load gets it.
pub struct Optimized {
    /// The optimised graph.
    pub model: OptimizedModel,
    /// Read from the cache, or optimised now.
    pub source: Provenance,
    /// The session that optimised it, when it was optimised now (`OptimizedModel::optimize`).
    pub optimizing_session: Option<Engine>,
}

impl Optimized {
    fn made((model, session): (OptimizedModel, Engine)) -> Optimized {
        Optimized { model, source: Provenance::Optimized, optimizing_session: Some(session) }
    }
}

/// Where a load's optimised model came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Provenance {
    /// Read from the cache.
    Cached,
    /// Optimised now (and kept, when there is a cache).
    Optimized,
}

impl Provenance {
    /// The `source` label of `effloc_optimized_models_total`.
    pub fn label(self) -> &'static str {
        match self {
            Provenance::Cached => "cached",
            Provenance::Optimized => "optimized",
        }
    }
}

/// A folder of optimised models by their source's hash, bounded in bytes, this user's only.
#[derive(Debug, Clone)]
pub struct OptimizedCache {
    dir: PathBuf,
    max_bytes: u64,
    /// What every key shares: the ONNX Runtime build and the CPU (read at the first
    /// load, once the library is loaded).
    salt: OnceLock<String>,
}

/// One file of the cache, as the eviction policy sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Entry {
    pub name: String,
    pub bytes: u64,
    /// Last written or read.
    pub used: SystemTime,
}

/// The entries to delete so that the rest hold at most `max_bytes`: least recently
/// used first, never `keep` (the one just written or read).
pub(crate) fn entries_to_remove(mut entries: Vec<Entry>, max_bytes: u64, keep: &str) -> Vec<String> {
    let mut held: u64 = entries.iter().map(|e| e.bytes).sum();
    entries.sort_by(|a, b| a.used.cmp(&b.used).then_with(|| a.name.cmp(&b.name)));
    let mut remove = Vec::new();
    for entry in entries {
        if held <= max_bytes {
            break;
        }
        if entry.name != keep {
            held -= entry.bytes;
            remove.push(entry.name);
        }
    }
    remove
}

impl OptimizedCache {
    /// The cache in `dir` (created if missing), holding at most `max_bytes`.
    pub fn open(dir: &Path, max_bytes: u64) -> Result<OptimizedCache, CacheError> {
        let unusable = |message: String| CacheError::Unusable { dir: dir.to_path_buf(), message };
        std::fs::DirBuilder::new().recursive(true).mode(0o700).create(dir).map_err(|e| unusable(e.to_string()))?;
        let meta = std::fs::metadata(dir).map_err(|e| unusable(e.to_string()))?;
        // SAFETY: geteuid has no preconditions and cannot fail.
        let uid = unsafe { libc::geteuid() };
        if meta.uid() != uid {
            return Err(unusable(format!("owned by uid {}, not this process's {uid}", meta.uid())));
        }
        if meta.permissions().mode() & 0o022 != 0 {
            return Err(unusable(format!(
                "others may write to it (mode {:o}); its files become ONNX Runtime sessions",
                meta.permissions().mode() & 0o777
            )));
        }
        Ok(OptimizedCache { dir: dir.to_path_buf(), max_bytes, salt: OnceLock::new() })
    }

    /// The cache's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// `onnx`'s optimised model: from the cache, or optimised now (then kept) on a
    /// session with `threads`. Blocking. A cache that cannot be read or written only
    /// costs the optimisation.
    pub fn optimized(
        &self,
        env: &Environment,
        path: &Path,
        onnx: &[u8],
        threads: Threads,
    ) -> Result<Optimized, ModelError> {
        let name = self.entry_name(onnx);
        let entry = self.dir.join(&name);
        if let Ok(bytes) = std::fs::read(&entry) {
            touch(&entry);
            let model = OptimizedModel::from_bytes(bytes);
            return Ok(Optimized { model, source: Provenance::Cached, optimizing_session: None });
        }
        let aside = self.dir.join(format!(".{name}.{}", unique_suffix()));
        let optimized = match OptimizedModel::optimize(env, path, onnx, &aside, threads) {
            Ok(model) => model,
            Err(e) => {
                let _ = std::fs::remove_file(&aside);
                // The folder's file system full (a cap above its free space): the cache
                // gives its room back rather than fail the load. Any other failure is the
                // model's own, and the cache stays.
                if self.has_room_for(onnx.len()) {
                    return Err(e);
                }
                tracing::warn!(cache = %self.dir.display(), error = %e,
                               "no room to optimise into the cache: emptying it and optimising without it");
                self.trim(0, "");
                return optimize_uncached(env, path, onnx, threads);
            }
        };
        match std::fs::rename(&aside, &entry) {
            Ok(()) => self.trim(self.max_bytes, &name),
            Err(e) => {
                let _ = std::fs::remove_file(&aside);
                tracing::warn!(entry = %entry.display(), error = %e, "cannot keep the optimised model");
            }
        }
        Ok(Optimized::made(optimized))
    }

    /// Whether the folder's file system has room for an optimised model of a `len`-byte
    /// model (about its size) twice over.
    fn has_room_for(&self, len: usize) -> bool {
        let Ok(dir) = std::ffi::CString::new(self.dir.as_os_str().as_encoded_bytes()) else { return true };
        // SAFETY: statvfs writes only into the struct it is given; the path is NUL-terminated.
        let mut stats: libc::statvfs = unsafe { std::mem::zeroed() };
        if unsafe { libc::statvfs(dir.as_ptr(), &mut stats) } != 0 {
            return true; // cannot tell: not a reason to empty the cache
        }
        #[allow(clippy::useless_conversion)] // u32 on some targets
        let free = u64::from(stats.f_bavail).saturating_mul(u64::from(stats.f_frsize));
        free >= 2 * len as u64 + (1 << 20)
    }

    /// Drops the entry for `onnx` (its sessions could not be built: a file damaged on
    /// disk, or written by a build the key does not tell apart).
    pub fn forget(&self, onnx: &[u8]) {
        let _ = std::fs::remove_file(self.dir.join(self.entry_name(onnx)));
    }

    fn entry_name(&self, onnx: &[u8]) -> String {
        let mut digest = Sha256::new();
        digest.update(self.salt.get_or_init(|| format!("{}\n{}", ort::info(), cpu_fingerprint())).as_bytes());
        digest.update([0u8]);
        digest.update(onnx);
        let hex: String = digest.finalize().iter().map(|b| format!("{b:02x}")).collect();
        format!("{hex}{ENTRY_SUFFIX}")
    }

    /// Deletes the least recently used entries beyond `max_bytes`, never `keep`.
    fn trim(&self, max_bytes: u64, keep: &str) {
        let Ok(listing) = std::fs::read_dir(&self.dir) else { return };
        let entries: Vec<Entry> = listing
            .filter_map(Result::ok)
            .filter_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                let meta = e.metadata().ok()?;
                (name.ends_with(ENTRY_SUFFIX) && !name.starts_with('.') && meta.is_file()).then(|| Entry {
                    name,
                    bytes: meta.len(),
                    used: meta.modified().unwrap_or(SystemTime::UNIX_EPOCH),
                })
            })
            .collect();
        for name in entries_to_remove(entries, max_bytes, keep) {
            tracing::debug!(entry = %name, "optimised-model cache: least recently used entry removed");
            let _ = std::fs::remove_file(self.dir.join(name));
        }
    }
}

/// `onnx`'s optimised model without a cache: written under the temporary folder (ONNX
/// Runtime writes it to a file only), read back and removed at once. Blocking.
pub fn optimize_uncached(
    env: &Environment,
    path: &Path,
    onnx: &[u8],
    threads: Threads,
) -> Result<Optimized, ModelError> {
    let aside = std::env::temp_dir().join(format!(".effloc-{}", unique_suffix()));
    let optimized = OptimizedModel::optimize(env, path, onnx, &aside, threads);
    let _ = std::fs::remove_file(&aside);
    optimized.map(Optimized::made)
}

/// Marks an entry used now (its modification time is the recency `trim` reads).
fn touch(entry: &Path) {
    if let Ok(file) = std::fs::File::open(entry) {
        let _ = file.set_modified(SystemTime::now());
    }
}

fn unique_suffix() -> String {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    format!("{}-{}.tmp", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed))
}

/// The CPU's vendor and instruction-set flags (Linux; elsewhere empty: the ONNX
/// Runtime build then keys alone).
fn cpu_fingerprint() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |key: &str| {
        info.lines()
            .find(|line| line.split(':').next().map(str::trim) == Some(key))
            .and_then(|line| line.split_once(':'))
            .map(|(_, value)| value.trim().to_string())
            .unwrap_or_default()
    };
    format!("{}\n{}", field("vendor_id"), field("flags"))
}

/// The default folder: this user's, under the temporary folder.
pub fn default_dir() -> PathBuf {
    // SAFETY: geteuid has no preconditions and cannot fail.
    let uid = unsafe { libc::geteuid() };
    std::env::temp_dir().join(format!("effloc-optimized-{uid}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn entry(name: &str, mib: u64, age_s: u64) -> Entry {
        let now = SystemTime::UNIX_EPOCH + Duration::from_secs(1_000_000);
        Entry { name: name.into(), bytes: mib << 20, used: now - Duration::from_secs(age_s) }
    }

    #[test]
    fn nothing_is_removed_under_the_cap() {
        let entries = vec![entry("a", 50, 10), entry("b", 50, 5)];
        assert!(entries_to_remove(entries, 100 << 20, "b").is_empty());
    }

    #[test]
    fn the_least_recently_used_go_first_until_the_rest_fit() {
        let entries = vec![entry("new", 50, 1), entry("old", 50, 30), entry("mid", 50, 20), entry("kept", 50, 0)];
        assert_eq!(entries_to_remove(entries, 100 << 20, "kept"), vec!["old", "mid"]);
    }

    #[test]
    fn the_entry_just_used_stays_even_when_it_alone_is_over() {
        let entries = vec![entry("big", 300, 0), entry("small", 10, 5)];
        assert_eq!(entries_to_remove(entries, 100 << 20, "big"), vec!["small"]);
    }

    #[test]
    fn a_zero_cap_keeps_only_the_entry_just_used() {
        let entries = vec![entry("a", 1, 3), entry("b", 1, 2), entry("c", 1, 1)];
        assert_eq!(entries_to_remove(entries, 0, "b"), vec!["a", "c"]);
    }

    #[test]
    fn a_folder_others_may_write_is_refused() {
        let dir = std::env::temp_dir().join(format!("effloc-cache-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        assert!(OptimizedCache::open(&dir, 1 << 30).is_ok(), "a new folder is this user's");
        assert_eq!(std::fs::metadata(&dir).unwrap().permissions().mode() & 0o777, 0o700);
        std::fs::set_permissions(&dir, std::fs::Permissions::from_mode(0o777)).unwrap();
        let refused = OptimizedCache::open(&dir, 1 << 30).unwrap_err().to_string();
        assert!(refused.contains("others may write"), "{refused}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
