//! How many requests are inside the pipeline now: what tells a request it has the
//! machine to itself (and may spread its refinement's matching over the idle cores).

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// Requests between their admission with an upload and their answer, counted.
#[derive(Debug, Clone, Default)]
pub struct Occupancy(Arc<AtomicUsize>);

/// One request counted in an [`Occupancy`] until dropped.
#[derive(Debug)]
pub struct Occupant(Arc<AtomicUsize>);

impl Occupancy {
    /// Counts one more request until the returned [`Occupant`] is dropped.
    pub fn enter(&self) -> Occupant {
        self.0.fetch_add(1, Ordering::Relaxed);
        Occupant(self.0.clone())
    }

    /// Requests inside now (a snapshot: others may arrive right after).
    pub fn now(&self) -> usize {
        self.0.load(Ordering::Relaxed)
    }
}

impl Drop for Occupant {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn occupants_are_counted_until_dropped() {
        let occupancy = Occupancy::default();
        let first = occupancy.enter();
        let second = occupancy.clone().enter();
        assert_eq!(occupancy.now(), 2);
        drop(first);
        assert_eq!(occupancy.now(), 1);
        drop(second);
        assert_eq!(occupancy.now(), 0);
    }
}
