//! gRPC messages paid for before they are read. tonic reads a message's 5-byte prefix
//! and then reserves and fills a buffer of the length it declares, all before the
//! handler runs: 64 calls declaring 12 MiB each and sending half grew the server by
//! ~400 MiB outside the byte budget. This body sits between hyper and tonic: at each
//! prefix it reserves the declared length from the budget (refused at once, before
//! tonic sees the prefix: the frame's usual over-budget answer), hands the reservation
//! to the handler ([`Reservations`], in the message's order) so the upload is counted
//! once, and holds the message to the minimum upload rate HTTP bodies have
//! (`body_too_slow`), so a trickling client cannot sit on what it reserved. A unary
//! call whose scene is known from its headers (`x-effloc-scene`, or the only scene
//! there is) is refused at its prefix too when that scene's queue is full (the HTTP
//! front end refuses such an upload from its headers). A refusal ends the body with its
//! status, which tonic answers the call with; the call's count reads it there
//! (`grpc_metrics`), though the handler never sees it.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;

use bytes::{Buf, Bytes};
use http_body::{Body, Frame, SizeHint};
use tokio::sync::Semaphore;
use tokio::time::Sleep;
use tonic::Status;

use crate::peer_uploads::UploadPlace;
use crate::upload_rate::{due, UploadRate};
use effloc_core::memory::{ByteBudget, Reservation};
use effloc_service::{ServiceError, UploadError};

/// The budget reserved for each message read so far and not yet taken by its handler.
#[derive(Clone, Default)]
pub(crate) struct Reservations(Arc<Mutex<VecDeque<Reservation>>>);

impl Reservations {
    /// The next message's reservation (messages are decoded in the order they came).
    pub(crate) fn take(&self) -> Option<Reservation> {
        self.0.lock().expect("never poisoned: no panics under it").pop_front()
    }

    fn push(&self, reservation: Reservation) {
        self.0.lock().expect("never poisoned: no panics under it").push_back(reservation);
    }
}

/// Where the parser stands in the stream of length-prefixed messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Position {
    /// In a prefix: `have` of its 5 bytes seen.
    Prefix { have: usize, bytes: [u8; 5] },
    /// In a message: `left` of its bytes to come, since `started`, `received` so far.
    Message { left: u64, started: Instant, received: u64 },
}

/// What a chunk of the body said: the lengths of the messages whose prefixes ended
/// in it, in order. A pure step over the framing, so it can be tested alone.
fn scan(mut position: Position, mut chunk: &[u8], now: Instant) -> (Position, Vec<u64>) {
    let mut declared = Vec::new();
    while !chunk.is_empty() {
        position = match position {
            Position::Prefix { have, mut bytes } => {
                let n = (5 - have).min(chunk.len());
                bytes[have..have + n].copy_from_slice(&chunk[..n]);
                chunk = &chunk[n..];
                if have + n < 5 {
                    Position::Prefix { have: have + n, bytes }
                } else {
                    let length = u64::from(u32::from_be_bytes([bytes[1], bytes[2], bytes[3], bytes[4]]));
                    declared.push(length);
                    match length {
                        0 => Position::Prefix { have: 0, bytes: [0; 5] },
                        left => Position::Message { left, started: now, received: 0 },
                    }
                }
            }
            Position::Message { left, started, received } => {
                let n = left.min(chunk.len() as u64);
                chunk = &chunk[n as usize..];
                match left - n {
                    0 => Position::Prefix { have: 0, bytes: [0; 5] },
                    left => Position::Message { left, started, received: received + n },
                }
            }
        };
    }
    (position, declared)
}

/// The queue a unary call's message will be admitted to, known before it is read.
pub(crate) struct QueueAhead {
    pub scene: String,
    pub admission: Arc<Semaphore>,
    pub capacity: usize,
}

/// A gRPC request body, budgeted message by message (see the module's comment).
pub(crate) struct BudgetedMessages<B> {
    body: B,
    budget: ByteBudget,
    /// Longer messages are left to tonic, which refuses them at their prefix.
    max_message: u64,
    reservations: Reservations,
    rate: UploadRate,
    position: Position,
    /// Fires when the message in progress falls behind the rate.
    timer: Option<Pin<Box<Sleep>>>,
    failed: bool,
    /// A unary call's queue: a message that would find it full is refused at its prefix.
    queue: Option<QueueAhead>,
    /// The peer's place for an upload arriving, held until the body ends.
    place: Option<UploadPlace>,
}

impl<B> BudgetedMessages<B> {
    pub(crate) fn new(
        body: B,
        budget: ByteBudget,
        max_message: usize,
        reservations: Reservations,
        rate: UploadRate,
    ) -> Self {
        let position = Position::Prefix { have: 0, bytes: [0; 5] };
        let max_message = max_message as u64;
        BudgetedMessages {
            body,
            budget,
            max_message,
            reservations,
            rate,
            position,
            timer: None,
            failed: false,
            queue: None,
            place: None,
        }
    }

    /// Holds `place` (one of the peer's uploads arriving) until the body ends.
    pub(crate) fn holding(mut self, place: Option<UploadPlace>) -> Self {
        self.place = place;
        self
    }

    /// Refuses the message at its prefix while `queue` has no place.
    pub(crate) fn with_queue(mut self, queue: Option<QueueAhead>) -> Self {
        self.queue = queue;
        self
    }

    /// Ends the body with `status`: the call's answer.
    fn refuse(&mut self, status: Status) -> Box<dyn std::error::Error + Send + Sync> {
        self.failed = true;
        self.place = None;
        Box::new(status)
    }
}

/// The frame's usual answer to `error` (a spent budget, a full queue, the peer's share
/// taken: the status the service maps it to), before a byte of the message is buffered.
fn refusal(error: impl Into<ServiceError>) -> Status {
    super::grpc::FrameFailure::from(error.into()).into()
}

impl<B> Body for BudgetedMessages<B>
where
    B: Body<Data = Bytes> + Unpin,
    B::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    type Data = Bytes;
    type Error = Box<dyn std::error::Error + Send + Sync>;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        if this.failed {
            return Poll::Ready(None);
        }
        match Pin::new(&mut this.body).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                let Some(data) = frame.data_ref() else { return Poll::Ready(Some(Ok(frame))) };
                let (position, declared) = scan(this.position, data.chunk(), Instant::now());
                for length in declared.into_iter().filter(|&l| l <= this.max_message) {
                    // The client address's share of the bytes arriving (the last prefix's
                    // message is the one arriving; those before it are whole).
                    if let Some(Err(share)) = this.place.as_mut().map(|place| place.set_arriving(length)) {
                        return Poll::Ready(Some(Err(this.refuse(refusal(share)))));
                    }
                    if let Some(queue) = this.queue.as_ref().filter(|q| q.admission.available_permits() == 0) {
                        let full = ServiceError::Overloaded { scene: queue.scene.clone(), capacity: queue.capacity };
                        return Poll::Ready(Some(Err(this.refuse(refusal(full)))));
                    }
                    match this.budget.try_reserve(usize::try_from(length).unwrap_or(usize::MAX)) {
                        Ok(reservation) => this.reservations.push(reservation),
                        Err(error) => return Poll::Ready(Some(Err(this.refuse(refusal(error))))),
                    }
                }
                this.position = position;
                if let (Position::Prefix { .. }, Some(place)) = (position, this.place.as_mut()) {
                    // Every message so far has arrived whole: its bytes are the handler's now.
                    let _ = place.set_arriving(0);
                }
                this.timer = match position {
                    Position::Message { started, received, .. } => {
                        Some(Box::pin(tokio::time::sleep_until(due(started, received, this.rate).into())))
                    }
                    Position::Prefix { .. } => None,
                };
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(Some(Err(error))) => {
                this.place = None;
                Poll::Ready(Some(Err(error.into())))
            }
            Poll::Ready(None) => {
                // Every message has arrived: the place goes to the peer's next upload.
                this.place = None;
                Poll::Ready(None)
            }
            Poll::Pending => {
                let Some(timer) = this.timer.as_mut() else { return Poll::Pending };
                if timer.as_mut().poll(cx).is_pending() {
                    return Poll::Pending;
                }
                let Position::Message { started, received, .. } = this.position else { return Poll::Pending };
                let slow = UploadError::TooSlow {
                    min_bytes_per_sec: this.rate.min_bytes_per_sec,
                    received,
                    elapsed: started.elapsed(),
                };
                Poll::Ready(Some(Err(this.refuse(refusal(slow)))))
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.failed || self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn prefix(length: u32) -> Vec<u8> {
        let mut p = vec![0u8];
        p.extend_from_slice(&length.to_be_bytes());
        p
    }

    #[test]
    fn the_scan_finds_every_declared_length_however_the_bytes_are_cut() {
        let now = Instant::now();
        let mut wire = prefix(3);
        wire.extend_from_slice(b"abc");
        wire.extend(prefix(0));
        wire.extend(prefix(12 << 20));
        wire.extend_from_slice(b"xy");
        for cut in 1..wire.len() {
            let start = Position::Prefix { have: 0, bytes: [0; 5] };
            let (middle, mut first) = scan(start, &wire[..cut], now);
            let (end, second) = scan(middle, &wire[cut..], now);
            first.extend(second);
            assert_eq!(first, vec![3, 0, 12 << 20], "cut at {cut}");
            assert_eq!(end, Position::Message { left: (12 << 20) - 2, started: now, received: 2 }, "cut at {cut}");
        }
    }

    #[test]
    fn a_message_whose_bytes_have_all_come_returns_to_a_prefix() {
        let now = Instant::now();
        let mut wire = prefix(2);
        wire.extend_from_slice(b"ok");
        let (end, declared) = scan(Position::Prefix { have: 0, bytes: [0; 5] }, &wire, now);
        assert_eq!((end, declared), (Position::Prefix { have: 0, bytes: [0; 5] }, vec![2]));
    }
}
