//! The batching decision: which lane a worker takes a batch from, how many jobs, or
//! until when it waits. A pure function of what is waiting, the time and the config,
//! so round robin, due times and `max_batch` are tested with made-up instants
//! (`engine::batcher` holds the lock and the jobs and applies it).

use std::time::{Duration, Instant};

/// One lane (a model version's queue) as the policy sees it.
#[derive(Debug, Clone, Copy)]
pub(crate) struct LaneView {
    pub waiting: usize,
    /// When its oldest job was queued.
    pub oldest: Instant,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Decision {
    /// Take `count` jobs from lane `lane`.
    Take { lane: usize, count: usize },
    /// Nothing is due: wait until the earliest lane is (or a job arrives).
    WaitUntil(Instant),
    /// No lanes: wait for a job.
    WaitForWork,
    /// Closed and drained: the worker exits.
    Done,
}

/// Looks at the lanes in turn from `next` (round robin, so a busy scene cannot
/// starve a quiet one) and takes the first that is due: a full batch waiting, its
/// oldest job older than `max_delay`, or the queue closing (drain without waiting).
pub(crate) fn decide(
    lanes: &[LaneView],
    next: usize,
    closed: bool,
    now: Instant,
    max_batch: usize,
    max_delay: Duration,
) -> Decision {
    if lanes.is_empty() {
        return if closed { Decision::Done } else { Decision::WaitForWork };
    }
    let mut earliest_due: Option<Instant> = None;
    for step in 0..lanes.len() {
        let lane = (next + step) % lanes.len();
        let view = lanes[lane];
        let due = view.oldest + max_delay;
        if view.waiting >= max_batch || now >= due || closed {
            return Decision::Take { lane, count: view.waiting.min(max_batch) };
        }
        earliest_due = Some(earliest_due.map_or(due, |e| e.min(due)));
    }
    Decision::WaitUntil(earliest_due.expect("some lane was looked at"))
}

/// Where the next look starts after taking from `lane`: the lane after it, or, when
/// the take emptied it (and it is removed), the lane that moved into its place.
pub(crate) fn next_after(lane: usize, emptied: bool, lanes_left: usize) -> usize {
    match (lanes_left, emptied) {
        (0, _) => 0,
        (n, true) => lane % n,
        (n, false) => (lane + 1) % n,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MAX_BATCH: usize = 4;
    const DELAY: Duration = Duration::from_millis(10);

    fn lane(waiting: usize, oldest: Instant) -> LaneView {
        LaneView { waiting, oldest }
    }

    #[test]
    fn a_full_batch_goes_at_once_and_at_most_max_batch() {
        let t0 = Instant::now();
        let lanes = [lane(9, t0)];
        assert_eq!(decide(&lanes, 0, false, t0, MAX_BATCH, DELAY), Decision::Take { lane: 0, count: 4 });
    }

    #[test]
    fn a_short_batch_waits_until_its_oldest_job_is_due() {
        let t0 = Instant::now();
        let lanes = [lane(2, t0), lane(1, t0 + Duration::from_millis(3))];
        assert_eq!(
            decide(&lanes, 0, false, t0 + Duration::from_millis(5), MAX_BATCH, DELAY),
            Decision::WaitUntil(t0 + DELAY)
        );
        assert_eq!(decide(&lanes, 0, false, t0 + DELAY, MAX_BATCH, DELAY), Decision::Take { lane: 0, count: 2 });
        // With no delay (the default), a lone job goes at once.
        let later = t0 + Duration::from_millis(3);
        assert_eq!(decide(&lanes, 1, false, later, MAX_BATCH, Duration::ZERO), Decision::Take { lane: 1, count: 1 });
    }

    #[test]
    fn lanes_take_turns_from_where_the_last_take_left_off() {
        let t0 = Instant::now();
        let lanes = [lane(8, t0), lane(8, t0), lane(8, t0)];
        let mut next = 0;
        let mut order = Vec::new();
        for _ in 0..6 {
            let Decision::Take { lane, .. } = decide(&lanes, next, false, t0, MAX_BATCH, DELAY) else { panic!() };
            order.push(lane);
            next = next_after(lane, false, lanes.len());
        }
        assert_eq!(order, [0, 1, 2, 0, 1, 2]);
        // A busy lane before a due quiet one does not keep it waiting: the quiet one is next.
        let lanes = [lane(40, t0), lane(1, t0)];
        assert_eq!(decide(&lanes, 1, false, t0, MAX_BATCH, Duration::ZERO), Decision::Take { lane: 1, count: 1 });
    }

    #[test]
    fn an_emptied_lane_hands_its_turn_to_the_one_that_moves_into_its_place() {
        assert_eq!(next_after(1, true, 2), 1); // lanes [a, b, c], b emptied: c is now at 1
        assert_eq!(next_after(2, true, 2), 0); // c emptied: wrap to a
        assert_eq!(next_after(2, false, 3), 0);
        assert_eq!(next_after(0, true, 0), 0);
    }

    #[test]
    fn closing_drains_without_waiting_and_then_ends() {
        let t0 = Instant::now();
        let lanes = [lane(1, t0)];
        assert_eq!(decide(&lanes, 0, true, t0, MAX_BATCH, DELAY), Decision::Take { lane: 0, count: 1 });
        assert_eq!(decide(&[], 0, true, t0, MAX_BATCH, DELAY), Decision::Done);
        assert_eq!(decide(&[], 0, false, t0, MAX_BATCH, DELAY), Decision::WaitForWork);
    }
}
