//! A counting gate whose waiters are served round robin by key (the scene): a scene
//! with a deep backlog cannot make a quiet scene's request wait behind all of it.
//! Bounds the images decoded at once, as a semaphore would.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::oneshot;

/// Places for a bounded kind of work (decoding), given out in turn between scenes so a
/// busy scene cannot starve a quiet one.
pub struct FairGate {
    state: Arc<Mutex<GateState>>,
}

struct GateState {
    free: usize,
    /// Waiters by key, in the order the keys take turns.
    waiting: VecDeque<(String, VecDeque<oneshot::Sender<Permit>>)>,
}

/// One place through the gate, given back when dropped.
pub(crate) struct Permit {
    state: Option<Arc<Mutex<GateState>>>,
}

fn lock(state: &Mutex<GateState>) -> MutexGuard<'_, GateState> {
    // Every change under the lock is a single push or pop: a panic cannot tear it.
    state.lock().unwrap_or_else(|p| p.into_inner())
}

impl FairGate {
    /// A gate of `places` places (at least one).
    pub fn new(places: usize) -> FairGate {
        FairGate { state: Arc::new(Mutex::new(GateState { free: places.max(1), waiting: VecDeque::new() })) }
    }

    /// Waits for a place; waiters of different keys take turns. Cancel-safe: a
    /// dropped waiter's place goes to the next.
    pub(crate) async fn enter(&self, key: &str) -> Permit {
        let receiver = {
            let mut state = lock(&self.state);
            if state.free > 0 && state.waiting.is_empty() {
                state.free -= 1;
                return Permit { state: Some(self.state.clone()) };
            }
            let (sender, receiver) = oneshot::channel();
            match state.waiting.iter_mut().find(|(k, _)| k == key) {
                Some((_, queue)) => queue.push_back(sender),
                None => state.waiting.push_back((key.to_string(), VecDeque::from([sender]))),
            }
            receiver
        };
        // The gate outlives its waiters (a sender is only dropped after a send).
        receiver.await.expect("the gate hands every waiter a permit")
    }
}

impl Drop for Permit {
    fn drop(&mut self) {
        let Some(shared) = self.state.take() else { return };
        let mut state = lock(&shared);
        // The next key in turn gets the place; a waiter that went away passes it on.
        while let Some((key, mut queue)) = state.waiting.pop_front() {
            let Some(sender) = queue.pop_front() else { continue };
            if !queue.is_empty() {
                state.waiting.push_back((key, queue));
            }
            match sender.send(Permit { state: Some(shared.clone()) }) {
                Ok(()) => return,
                // Not dropped here: that would take the lock we hold.
                Err(mut unsent) => drop(unsent.state.take()),
            }
        }
        state.free += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn waiters_of_two_keys_take_turns() {
        let gate = Arc::new(FairGate::new(1));
        let held = gate.enter("busy").await;
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let mut tasks = Vec::new();
        // Five busy waiters queue first, then one quiet one.
        for (i, key) in ["busy", "busy", "busy", "busy", "busy", "quiet"].into_iter().enumerate() {
            let (waiter, tx) = (gate.clone(), tx.clone());
            tasks.push(tokio::spawn(async move {
                let _permit = waiter.enter(key).await;
                tx.send((i, key)).unwrap();
            }));
            tokio::task::yield_now().await;
            while lock(&gate.state).waiting.iter().map(|(_, q)| q.len()).sum::<usize>() < i + 1 {
                tokio::task::yield_now().await;
            }
        }
        drop(held);
        for task in tasks {
            task.await.unwrap();
        }
        let order: Vec<&str> = std::iter::from_fn(|| rx.try_recv().ok()).map(|(_, key)| key).collect();
        // FIFO would put the quiet waiter last; taking turns puts it second.
        assert_eq!(order, ["busy", "quiet", "busy", "busy", "busy", "busy"]);
    }

    #[tokio::test]
    async fn a_cancelled_waiter_passes_its_place_on() {
        let gate = Arc::new(FairGate::new(1));
        let held = gate.enter("a").await;
        let cancelled = {
            let gate = gate.clone();
            tokio::spawn(async move { gate.enter("a").await })
        };
        while lock(&gate.state).waiting.is_empty() {
            tokio::task::yield_now().await;
        }
        cancelled.abort();
        let _ = cancelled.await;
        drop(held);
        // The place is free again: no deadlock, no lost permit.
        let again = tokio::time::timeout(std::time::Duration::from_secs(5), gate.enter("b")).await;
        assert!(again.is_ok(), "the place of a cancelled waiter was lost");
        assert_eq!(lock(&gate.state).free, 0);
    }
}
