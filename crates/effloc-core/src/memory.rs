//! The byte budget: memory held by admitted requests — their bodies from the moment
//! their size is known, their decoded frames and tensors — bounded as a whole, so 64
//! admitted uploads of 16 MiB cannot add up to a gigabyte. A request that does not fit
//! is refused at once (503, retry), before its body is read.

use std::sync::Arc;

use prometheus::IntGauge;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// Permits are KiB: a u32 of them covers 4 TiB.
const UNIT: usize = 1024;

/// A reservation the budget cannot hold now (503 `overloaded`: retry when requests in
/// flight have given theirs back).
#[derive(Debug, Clone, Copy)]
pub struct OverBudget {
    /// Bytes asked for.
    pub requested: usize,
    /// The whole budget (`--max-inflight-bytes`).
    pub budget: usize,
}

impl std::fmt::Display for OverBudget {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (needs, budget) = (self.requested.div_ceil(1024), self.budget >> 20);
        if self.requested > self.budget {
            // Retrying cannot help: say which flag to change.
            write!(
                f,
                "this request needs {needs} KiB, more than the whole memory budget ({budget} MiB); \
                       raise --max-inflight-bytes or lower --max-body-bytes / --max-pixels"
            )
        } else {
            write!(
                f,
                "the service holds its memory budget ({budget} MiB) in admitted requests; \
                       this one needs {needs} KiB more; retry shortly"
            )
        }
    }
}

impl std::error::Error for OverBudget {}

/// The bytes admitted requests may hold at once (bodies, decoded frames, tensors),
/// shared by both protocols; each request reserves before it allocates.
#[derive(Clone)]
pub struct ByteBudget {
    permits: Arc<Semaphore>,
    total: usize,
    held: IntGauge,
}

/// Bytes held for one request, given back when dropped.
pub struct Reservation {
    _permit: Option<OwnedSemaphorePermit>,
    bytes: usize,
    held: IntGauge,
}

impl Drop for Reservation {
    fn drop(&mut self) {
        self.held.sub(self.bytes as i64);
    }
}

impl ByteBudget {
    /// A budget of `total_bytes` (kept in KiB), its holdings shown on `held`.
    pub fn new(total_bytes: usize, held: IntGauge) -> ByteBudget {
        let units = (total_bytes / UNIT).clamp(1, Semaphore::MAX_PERMITS.min(u32::MAX as usize));
        ByteBudget { permits: Arc::new(Semaphore::new(units)), total: units * UNIT, held }
    }

    /// The whole budget, in bytes.
    pub fn total(&self) -> usize {
        self.total
    }

    /// Reserves `bytes` now, or says the budget is spent.
    pub fn try_reserve(&self, bytes: usize) -> Result<Reservation, OverBudget> {
        let units = bytes.div_ceil(UNIT);
        let permit = match units {
            0 => None,
            n => Some(
                u32::try_from(n)
                    .ok()
                    .and_then(|n| self.permits.clone().try_acquire_many_owned(n).ok())
                    .ok_or(OverBudget { requested: bytes, budget: self.total })?,
            ),
        };
        self.held.add(bytes as i64);
        Ok(Reservation { _permit: permit, bytes, held: self.held.clone() })
    }
}

/// A quarter of the memory this process may use (`memory_limit`); at least 64 MiB.
pub fn default_budget() -> usize {
    usize::try_from(memory_limit() / 4).unwrap_or(usize::MAX).max(64 << 20)
}

/// Half of the memory this process may use (`memory_limit`), for resident scenes: with
/// the byte budget's quarter, a quarter is left for the process itself (the runtime,
/// the shared activation arena, connections).
pub fn default_resident_cap() -> u64 {
    memory_limit() / 2
}

/// The memory this process may use: the cgroup's limit (a container's) where there is
/// one, else the machine's.
pub(crate) fn memory_limit() -> u64 {
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max")
        .ok()
        .and_then(|s| s.trim().parse::<u64>().ok())
        .or_else(|| {
            std::fs::read_to_string("/sys/fs/cgroup/memory/memory.limit_in_bytes")
                .ok()
                .and_then(|s| s.trim().parse::<u64>().ok())
                .filter(|limit| *limit < (1 << 60))
        });
    let machine = std::fs::read_to_string("/proc/meminfo").ok().and_then(|s| {
        s.lines().find(|l| l.starts_with("MemTotal:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
    });
    match (cgroup, machine.map(|kib| kib * 1024)) {
        (Some(limit), Some(total)) => limit.min(total),
        (Some(limit), None) => limit,
        (None, Some(total)) => total,
        (None, None) => 1 << 30,
    }
}

/// Gives freed heap memory back to the system. glibc keeps what a freed session
/// held (tens of MiB of weights) for reuse, so without this an evicted or replaced
/// scene would not lower the process's RSS, and the resident cap could not be kept.
pub fn return_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim has no preconditions.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// This process's resident memory, from /proc (0 where there is none): what a scene's
/// load and settle are measured by.
pub fn resident_bytes() -> u64 {
    let pages = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|v| v.parse::<u64>().ok()))
        .unwrap_or(0);
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    pages * u64::try_from(page).unwrap_or(4096)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reservations_are_refused_past_the_budget_and_given_back() {
        let held = IntGauge::new("held", "held").unwrap();
        let budget = ByteBudget::new(10 * 1024, held.clone());
        let a = budget.try_reserve(6 * 1024).unwrap();
        assert!(budget.try_reserve(5 * 1024).is_err());
        let b = budget.try_reserve(4 * 1024).unwrap();
        assert_eq!(held.get(), 10 * 1024);
        drop(a);
        assert!(budget.try_reserve(6 * 1024).is_ok());
        drop(b);
        assert_eq!(held.get(), 0);
        assert!(budget.try_reserve(11 * 1024).is_err(), "more than the whole budget");
        assert!(default_budget() >= 64 << 20);
    }
}
