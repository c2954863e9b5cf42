//! How fast requests may make cold scenes load: a token bucket, pure, so its policy is
//! tested without models or clocks.
//!
//! A load on request costs 0.8-1.7 s of a core for a full EffLoc, and once the resident
//! cap is full each evicts another scene. Without a bound, a client that names one cold
//! scene after another keeps the loads' cores busy and every other client's scenes
//! evicted. Loads that have to evict draw on this bucket (loads into free room do not:
//! a pod taking its share of a fleet's scenes, bounded by the cap); it lets a burst
//! through and then `--max-cold-loads-per-minute`; a request that finds it empty is
//! answered 503 `scene_loading` with the time until the next load may start, and loads
//! and evicts nothing.

use std::time::{Duration, Instant};

/// The bound: loads a minute, and how many may come at once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoadPacing {
    /// 0: unbounded.
    pub per_minute: u32,
    /// Cold loads that may start at once after a quiet spell.
    pub burst: u32,
}

impl LoadPacing {
    /// `per_minute` loads a minute, a burst of a quarter of them (at least one).
    pub fn per_minute(per_minute: u32) -> LoadPacing {
        LoadPacing { per_minute, burst: (per_minute / 4).max(1) }
    }
}

/// The bucket's state: the loads it may let through now, as of `at`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bucket {
    tokens: f64,
    at: Option<Instant>,
}

impl Bucket {
    /// A full bucket.
    pub fn full(pacing: LoadPacing) -> Bucket {
        Bucket { tokens: f64::from(pacing.burst), at: None }
    }

    /// Takes one load's place at `now`, or says how long until there is one.
    pub fn take(&mut self, pacing: LoadPacing, now: Instant) -> Result<(), Duration> {
        if pacing.per_minute == 0 {
            return Ok(());
        }
        let per_second = f64::from(pacing.per_minute) / 60.0;
        if let Some(at) = self.at {
            let refilled = now.saturating_duration_since(at).as_secs_f64() * per_second;
            self.tokens = (self.tokens + refilled).min(f64::from(pacing.burst));
        }
        self.at = Some(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            return Ok(());
        }
        Err(Duration::from_secs_f64((1.0 - self.tokens) / per_second))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_passes_then_the_rate() {
        let pacing = LoadPacing::per_minute(60);
        assert_eq!(pacing.burst, 15);
        let mut bucket = Bucket::full(pacing);
        let t0 = Instant::now();
        for _ in 0..15 {
            assert_eq!(bucket.take(pacing, t0), Ok(()));
        }
        let wait = bucket.take(pacing, t0).unwrap_err();
        assert!((wait.as_secs_f64() - 1.0).abs() < 1e-9, "{wait:?}");
        // Half a second later: half a load's place.
        let wait = bucket.take(pacing, t0 + Duration::from_millis(500)).unwrap_err();
        assert!((wait.as_secs_f64() - 0.5).abs() < 1e-6, "{wait:?}");
        assert_eq!(bucket.take(pacing, t0 + Duration::from_millis(1000)), Ok(()));
        assert!(bucket.take(pacing, t0 + Duration::from_millis(1000)).is_err());
    }

    #[test]
    fn an_idle_bucket_refills_to_its_burst_only() {
        let pacing = LoadPacing::per_minute(8);
        let mut bucket = Bucket::full(pacing);
        let t0 = Instant::now();
        assert_eq!((bucket.take(pacing, t0), bucket.take(pacing, t0)), (Ok(()), Ok(())));
        assert!(bucket.take(pacing, t0).is_err());
        let later = t0 + Duration::from_secs(3600);
        assert_eq!((bucket.take(pacing, later), bucket.take(pacing, later)), (Ok(()), Ok(())));
        let wait = bucket.take(pacing, later).unwrap_err();
        assert!((wait.as_secs_f64() - 7.5).abs() < 1e-6, "{wait:?}");
    }

    #[test]
    fn zero_is_unbounded() {
        let pacing = LoadPacing::per_minute(0);
        let mut bucket = Bucket::full(pacing);
        let t0 = Instant::now();
        assert!((0..10_000).all(|_| bucket.take(pacing, t0).is_ok()));
    }
}
