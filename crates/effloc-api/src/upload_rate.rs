//! A minimum upload rate for request bodies. A body's bytes are reserved from its
//! declared size before it is read, so a client that declares 4 MiB and sends a byte
//! a second would hold 4 MiB of the budget for the whole request timeout: 64 of them
//! hold 256 MiB and everyone else gets 503. A body that falls behind the rate (after
//! a short grace for the connection to get going) is ended with 408 instead.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::body::Body;
use bytes::Bytes;
use http_body::{Frame, SizeHint};
use tokio::time::Sleep;

use effloc_service::UploadError;

/// The rate an upload must keep up with (`--min-upload-rate`), after a grace.
#[derive(Debug, Clone, Copy)]
pub struct UploadRate {
    /// Bytes a second a body must keep up with, on average from its start.
    pub min_bytes_per_sec: u64,
    /// Time before the rate applies.
    pub grace: Duration,
}

/// When a body that started at `started` and has delivered `received` bytes falls
/// behind the rate: the grace, plus the time those bytes buy at the rate.
pub fn due(started: Instant, received: u64, rate: UploadRate) -> Instant {
    let bought = Duration::from_secs_f64(received as f64 / rate.min_bytes_per_sec.max(1) as f64);
    started + rate.grace + bought
}

#[derive(Debug, Clone, Copy, thiserror::Error)]
#[error("the upload fell below {min_bytes_per_sec} bytes/s ({received} bytes in {elapsed:?})")]
pub(crate) struct TooSlow {
    pub min_bytes_per_sec: u64,
    pub received: u64,
    pub elapsed: Duration,
}

impl From<TooSlow> for UploadError {
    fn from(slow: TooSlow) -> UploadError {
        let TooSlow { min_bytes_per_sec, received, elapsed } = slow;
        UploadError::TooSlow { min_bytes_per_sec, received, elapsed }
    }
}

/// Set when a body was ended for being too slow: the handler answers 408
/// `body_too_slow`, not the generic "failed to read the body" (which is all the body's
/// reader passes on).
#[derive(Debug, Clone, Default)]
pub struct SlowFlag(Arc<OnceLock<TooSlow>>);

impl SlowFlag {
    /// How the body fell behind, if it did.
    pub(crate) fn too_slow(&self) -> Option<TooSlow> {
        self.0.get().copied()
    }
}

/// `body`, ended with [`TooSlow`] once it falls behind `rate`.
pub fn limit(body: Body, rate: UploadRate) -> (Body, SlowFlag) {
    let flag = SlowFlag::default();
    let started = Instant::now();
    let timer = Box::pin(tokio::time::sleep_until(due(started, 0, rate).into()));
    (Body::new(MinRate { body, rate, started, received: 0, timer, flag: flag.clone() }), flag)
}

struct MinRate {
    body: Body,
    rate: UploadRate,
    started: Instant,
    received: u64,
    timer: Pin<Box<Sleep>>,
    flag: SlowFlag,
}

impl http_body::Body for MinRate {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let this = &mut *self;
        match Pin::new(&mut this.body).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                if let Some(data) = frame.data_ref() {
                    this.received += data.len() as u64;
                    this.timer.as_mut().reset(due(this.started, this.received, this.rate).into());
                }
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Pending => match this.timer.as_mut().poll(cx) {
                Poll::Ready(()) => {
                    let slow = TooSlow {
                        min_bytes_per_sec: this.rate.min_bytes_per_sec,
                        received: this.received,
                        elapsed: this.started.elapsed(),
                    };
                    let _ = this.flag.0.set(slow);
                    Poll::Ready(Some(Err(axum::Error::new(slow))))
                }
                Poll::Pending => Poll::Pending,
            },
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.body.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.body.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_byte_buys_time_at_the_rate_after_the_grace() {
        let rate = UploadRate { min_bytes_per_sec: 1000, grace: Duration::from_secs(2) };
        let t0 = Instant::now();
        assert_eq!(due(t0, 0, rate), t0 + Duration::from_secs(2));
        assert_eq!(due(t0, 500, rate), t0 + Duration::from_millis(2500));
        assert_eq!(due(t0, 10_000, rate), t0 + Duration::from_secs(12));
        let zero = UploadRate { min_bytes_per_sec: 0, ..rate };
        assert_eq!(due(t0, 1, zero), t0 + Duration::from_secs(3), "a zero rate is read as 1 B/s, not a division by 0");
    }

    #[tokio::test]
    async fn a_trickling_body_is_ended_and_flagged() {
        use http_body_util::BodyExt;
        let (sender, receiver) = tokio::sync::mpsc::channel::<Result<Frame<Bytes>, axum::Error>>(4);
        let stream = tokio_stream::wrappers::ReceiverStream::new(receiver);
        let body = Body::new(http_body_util::StreamBody::new(stream));
        let rate = UploadRate { min_bytes_per_sec: 100, grace: Duration::from_millis(100) };
        let started = Instant::now();
        let (mut body, flag) = limit(body, rate);
        sender.send(Ok(Frame::data(Bytes::from_static(&[0; 5])))).await.unwrap();
        assert_eq!(body.frame().await.unwrap().unwrap().into_data().unwrap().len(), 5);
        assert!(flag.too_slow().is_none());
        // 5 bytes bought 50 ms past the 100 ms grace; then nothing comes.
        let error = body.frame().await.unwrap().unwrap_err();
        let waited = started.elapsed();
        assert!(flag.too_slow().is_some_and(|slow| slow.min_bytes_per_sec == 100 && slow.received == 5));
        assert!(waited >= Duration::from_millis(150) && waited < Duration::from_secs(2), "{waited:?}");
        assert!(error.to_string().contains("fell below 100 bytes/s (5 bytes in"), "{error}");
        drop(sender);
    }
}
