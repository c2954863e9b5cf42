//! The accept loop of every listener (HTTP, admin, gRPC), in place of `axum::serve`
//! and tonic's server, for what they cannot bound: how many connections are open at
//! once, how long a connection may stay open without a request in progress, how old
//! it may grow, and what HTTP/2 lets one connection hold (streams, header bytes, a
//! peer that stopped answering pings). A connection that never begins a request is
//! closed after the header timeout whatever protocol it speaks: neither an HTTP/1
//! trickler nor a client that sends the HTTP/2 preface and then idles holds a place.
//! A closing connection lingers (reads and drops what its client still sends, bounded)
//! so a client refused mid-upload reads its answer instead of a reset.
//! An answer its client does not read (an HTTP/2 window left at 0, a full socket)
//! waits at most the send timeout, as nginx's `send_timeout`: then the connection is
//! dropped, and with it every stream's future and what it held (queue and decoding
//! places, budget bytes).
//! On shutdown: stop accepting, let every request in progress finish, close the rest.
//! Every close is counted by why (`effloc_connections_closed_total`).

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use bytes::Buf;
use http_body::{Body, Frame, SizeHint};
use hyper::body::Incoming;
use hyper::{Request, Response};
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{oneshot, watch, Semaphore};
use tokio_util::sync::CancellationToken;

/// After a connection is told to close (HTTP/2: GOAWAY) with no request in
/// progress, how long the peer gets to go before the socket is dropped.
const CLOSE_GRACE: Duration = Duration::from_secs(1);

/// What every connection of a listener is held to (the `--max-connections` and
/// `--*-timeout-ms` flags).
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Connections open at once; at the cap the server stops accepting (the kernel's
    /// backlog holds the next ones) until one closes.
    pub max_connections: usize,
    /// A new connection must begin its first request within it (any protocol); HTTP/1
    /// also from each moment the connection is ready for a request to its headers' end.
    pub header_timeout: Duration,
    /// A connection with no request in progress for this long is closed.
    pub idle_timeout: Duration,
    /// Connections are closed gracefully (GOAWAY; a stream is asked to end) at this age,
    /// and dropped `max_age_grace` later: lets a load balancer spread long-lived
    /// clients over new pods. `None`: no limit.
    pub max_age: Option<Duration>,
    /// How long a connection past its maximum age may take to finish its calls.
    pub max_age_grace: Duration,
    /// Longest an answer's next bytes may wait for the client to take them (its HTTP/2
    /// window, its socket): then the connection is dropped.
    pub send_timeout: Duration,
    /// What an HTTP/2 connection advertises and keeps to.
    pub http2: Http2Limits,
}

/// HTTP/2's own bounds of one connection (gRPC's, and HTTP clients' that speak h2).
#[derive(Debug, Clone, Copy)]
pub struct Http2Limits {
    /// SETTINGS_MAX_CONCURRENT_STREAMS: requests one connection may have open at once.
    pub max_concurrent_streams: u32,
    /// SETTINGS_MAX_HEADER_LIST_SIZE, in bytes.
    pub max_header_list_size: u32,
    /// A PING this often; a peer that does not answer within `keep_alive_timeout` is
    /// dropped (a vanished client, not an idle one: the idle timeout is for those).
    pub keep_alive_interval: Duration,
    /// How long a PING may go unanswered.
    pub keep_alive_timeout: Duration,
}

/// Which protocols a listener speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocols {
    /// HTTP/1.1, and cleartext HTTP/2 for a client that opens with its preface.
    Http1AndH2c,
    /// HTTP/2 only (gRPC).
    Http2,
}

/// In each request's extensions: cancelled when its connection starts to close (idle,
/// max age, shutdown), so a long stream can end itself cleanly rather than be cut.
#[derive(Debug, Clone)]
pub(crate) struct ConnectionDraining(pub CancellationToken);

type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// Told of every connection a listener closes, with why ([`Closed::label`]).
pub type CloseCounter = Arc<dyn Fn(Closed) + Send + Sync>;

/// What a listener serves: a hyper service (per request, shared by the connections)
/// whose responses hyper can send.
pub trait ListenerService:
    hyper::service::Service<
        Request<Incoming>,
        Response = Response<Self::ResponseBody>,
        Error: Into<BoxError>,
        Future: Send + 'static,
    > + Clone
    + Send
    + Sync
    + 'static
{
    /// The body of its answers.
    type ResponseBody: Body<Data: Send, Error: Into<BoxError>> + Unpin + Send + 'static;
}

impl<S, B> ListenerService for S
where
    S: hyper::service::Service<Request<Incoming>, Response = Response<B>> + Clone + Send + Sync + 'static,
    S::Future: Send + 'static,
    S::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
    B: Body + Unpin + Send + 'static,
    B::Data: Send,
    B::Error: Into<Box<dyn std::error::Error + Send + Sync>>,
{
    type ResponseBody = B;
}

/// Serves `service` on `listener` until `stop`, then drains.
pub async fn serve<S: ListenerService>(
    listener: TcpListener,
    service: S,
    protocols: Protocols,
    limits: ConnectionLimits,
    closed: CloseCounter,
    stop: CancellationToken,
) -> std::io::Result<()> {
    let builder = Arc::new(builder(protocols, &limits));
    let places = limits.max_connections.clamp(1, Semaphore::MAX_PERMITS.min(u32::MAX as usize));
    let open = Arc::new(Semaphore::new(places));
    loop {
        let place = tokio::select! {
            place = open.clone().acquire_owned() => place.expect("the semaphore is never closed"),
            _ = stop.cancelled() => break,
        };
        let (stream, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(accepted) => accepted,
                Err(error) => {
                    // Out of file descriptors and the like: pause, do not spin.
                    tracing::warn!(%error, "accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = stop.cancelled() => break,
        };
        let _ = stream.set_nodelay(true);
        let (builder, service, stop, closed) = (builder.clone(), service.clone(), stop.clone(), closed.clone());
        tokio::spawn(async move {
            let (socket, returned) = ReturnedSocket::new(stream);
            let (spoke, why) = serve_connection(&builder, TokioIo::new(socket), service, peer.ip(), limits, stop).await;
            closed(why);
            // HTTP/2 ends with GOAWAY, which tells the client what was not read; only an
            // HTTP/1 close needs the linger.
            if let (true, Ok(stream)) = (spoke.http1, returned.await) {
                linger(stream).await;
            }
            tracing::debug!(%peer, reason = why.label(), "connection closed");
            drop(place);
        });
    }
    drop(listener);
    // Every connection holds a place until it has closed: all places back, all closed.
    let _all = open.acquire_many(places as u32).await;
    Ok(())
}

/// At shutdown, how long an idle HTTP/1 keep-alive connection stays open for a request
/// its client may already have sent (HTTP/1 has no GOAWAY: the client learns of the
/// close only from `Connection: close` on an answer, or from the FIN).
const SHUTDOWN_DRAIN: Duration = Duration::from_secs(1);

/// How long a closing connection goes on reading (and dropping) what its client still
/// sends, in all and between reads.
const LINGER_TIME: Duration = Duration::from_secs(2);
const LINGER_QUIET: Duration = Duration::from_millis(250);

/// Closes a connection as nginx's lingering close does. A client refused before its
/// upload was read goes on sending it; closing a socket with unread bytes sends a reset,
/// which destroys the answer before the client reads it (most clients send their whole
/// body first). So: end our side (FIN), read and drop what still comes until the client
/// closes, goes quiet, or the bounded time is up, then close.
async fn linger(mut stream: TcpStream) {
    let _ = stream.shutdown().await;
    let until = Instant::now() + LINGER_TIME;
    let mut sink = [0u8; 16 * 1024];
    loop {
        let wait = LINGER_QUIET.min(until.saturating_duration_since(Instant::now()));
        match tokio::time::timeout(wait, stream.read(&mut sink)).await {
            Ok(Ok(n)) if n > 0 => continue,
            _ => return,
        }
    }
}

/// A connection's socket that hyper owns while serving and hands back when it drops
/// it, so the close can linger.
struct ReturnedSocket {
    stream: Option<TcpStream>,
    back: Option<oneshot::Sender<TcpStream>>,
}

impl ReturnedSocket {
    fn new(stream: TcpStream) -> (ReturnedSocket, oneshot::Receiver<TcpStream>) {
        let (back, returned) = oneshot::channel();
        (ReturnedSocket { stream: Some(stream), back: Some(back) }, returned)
    }

    fn stream(&mut self) -> Pin<&mut TcpStream> {
        Pin::new(self.stream.as_mut().expect("present until dropped"))
    }
}

impl Drop for ReturnedSocket {
    fn drop(&mut self) {
        if let (Some(stream), Some(back)) = (self.stream.take(), self.back.take()) {
            let _ = back.send(stream);
        }
    }
}

impl AsyncRead for ReturnedSocket {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        self.stream().poll_read(cx, buf)
    }
}

impl AsyncWrite for ReturnedSocket {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        self.stream().poll_write(cx, buf)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        self.stream().poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.as_ref().is_some_and(|s| s.is_write_vectored())
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        self.stream().poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        self.stream().poll_shutdown(cx)
    }
}

fn builder(protocols: Protocols, limits: &ConnectionLimits) -> auto::Builder<TokioExecutor> {
    let mut builder = auto::Builder::new(TokioExecutor::new());
    if protocols == Protocols::Http2 {
        builder = builder.http2_only();
    }
    builder.http1().timer(TokioTimer::new()).header_read_timeout(limits.header_timeout);
    let h2 = limits.http2;
    builder
        .http2()
        .timer(TokioTimer::new())
        .max_concurrent_streams(h2.max_concurrent_streams)
        .max_header_list_size(h2.max_header_list_size)
        .keep_alive_interval(h2.keep_alive_interval)
        .keep_alive_timeout(h2.keep_alive_timeout)
        // Streams a client opens and resets at once (the "rapid reset" attack).
        .max_pending_accept_reset_streams(Some(20));
    builder
}

/// Drives one connection to its end under the close policy ([`verdict`]); what it did.
async fn serve_connection<S: ListenerService>(
    builder: &auto::Builder<TokioExecutor>,
    io: TokioIo<ReturnedSocket>,
    service: S,
    peer: std::net::IpAddr,
    limits: ConnectionLimits,
    stop: CancellationToken,
) -> (Activity, Closed) {
    let opened = Instant::now();
    let (activity, mut changes) = watch::channel(Activity::default());
    let activity = Arc::new(activity);
    let draining = CancellationToken::new();
    let sends = Arc::new(Sends { activity: activity.clone(), next: AtomicU64::new(0), waiting: Mutex::default() });
    let tracked = Tracked { inner: service, activity, sends, draining: draining.clone(), peer };
    let connection = builder.serve_connection(io, tracked);
    tokio::pin!(connection);
    let mut closing: Option<Closing> = None;
    let mut stopped: Option<Instant> = None;
    loop {
        let now = Instant::now();
        if stopped.is_none() && stop.is_cancelled() {
            // From now on HTTP/1 answers say `Connection: close` and streams end.
            stopped = Some(now);
            draining.cancel();
        }
        let activity = *changes.borrow_and_update();
        let recheck = match verdict(opened, activity, closing, stopped, now, &limits) {
            Verdict::Open { recheck } => recheck,
            Verdict::Close(reason) => {
                tracing::debug!(?reason, "closing connection");
                connection.as_mut().graceful_shutdown();
                draining.cancel();
                let forced = (reason == CloseReason::MaxAge).then(|| now + limits.max_age_grace);
                closing = Some(Closing { since: now, forced, reason });
                continue;
            }
            Verdict::Drop(why) => return (activity, why),
        };
        let sleep = async {
            match recheck {
                Some(at) => tokio::time::sleep_until(at.into()).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            result = connection.as_mut() => {
                if let Err(error) = result {
                    // Header timeouts, resets, clients that vanish: routine, not errors.
                    tracing::debug!(error = %error, "connection ended");
                }
                let why = closing.map_or(Closed::Ended, |c| c.reason.into());
                return (*changes.borrow(), why);
            }
            _ = changes.changed() => {}
            _ = sleep => {}
            _ = stop.cancelled(), if stopped.is_none() => {}
        }
    }
}

/// What a connection is doing, as its requests report it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct Activity {
    /// Requests begun whose responses have not ended.
    pub in_progress: usize,
    /// When the last request ended; `None`: none has.
    pub last_ended: Option<Instant>,
    /// Whether any request has begun.
    pub used: bool,
    /// Whether a request came over HTTP/1.
    pub http1: bool,
    /// Since when the longest-waiting answer has had bytes its client did not take.
    pub unsent_since: Option<Instant>,
}

/// A connection told to close.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Closing {
    pub since: Instant,
    /// Dropped then even with requests in progress (max age's grace).
    pub forced: Option<Instant>,
    pub reason: CloseReason,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum CloseReason {
    Shutdown,
    Idle,
    MaxAge,
}

/// Why a connection closed, as `effloc_connections_closed_total` counts it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Closed {
    /// The client closed it (or hyper ended it: an HTTP/1 header timeout, a protocol error).
    Ended,
    /// It never began a request within the header timeout.
    Silent,
    /// No request in progress for the idle timeout.
    Idle,
    /// At `--*-max-connection-age-ms`: closed gracefully so a balancer can move its client.
    MaxAge,
    /// An answer waited longer than the send timeout for its client to take it.
    SendTimeout,
    /// The server is shutting down.
    Shutdown,
}

impl Closed {
    /// Every reason, for the metrics' label values.
    pub const ALL: [Closed; 6] =
        [Closed::Ended, Closed::Silent, Closed::Idle, Closed::MaxAge, Closed::SendTimeout, Closed::Shutdown];

    /// The `why` label of `effloc_connections_closed_total`.
    pub fn label(self) -> &'static str {
        match self {
            Closed::Ended => "ended",
            Closed::Silent => "silent",
            Closed::Idle => "idle",
            Closed::MaxAge => "max_age",
            Closed::SendTimeout => "send_timeout",
            Closed::Shutdown => "shutdown",
        }
    }
}

impl From<CloseReason> for Closed {
    fn from(reason: CloseReason) -> Closed {
        match reason {
            CloseReason::Shutdown => Closed::Shutdown,
            CloseReason::Idle => Closed::Idle,
            CloseReason::MaxAge => Closed::MaxAge,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Verdict {
    /// Keep serving; decide again at `recheck` (or on the next change).
    Open { recheck: Option<Instant> },
    /// Close gracefully: HTTP/1 after the request in progress, HTTP/2 with GOAWAY.
    Close(CloseReason),
    /// Drop the socket now: nothing on it is worth waiting for.
    Drop(Closed),
}

/// The close policy, a pure function of the connection's state and the time.
pub(crate) fn verdict(
    opened: Instant,
    activity: Activity,
    closing: Option<Closing>,
    stopped: Option<Instant>,
    now: Instant,
    limits: &ConnectionLimits,
) -> Verdict {
    let idle = activity.in_progress == 0;
    // An answer its client does not take: nothing graceful can end it (a GOAWAY waits
    // for the stream), so whatever the state, the connection goes.
    let unsent_until = activity.unsent_since.map(|since| since + limits.send_timeout);
    if unsent_until.is_some_and(|at| now >= at) {
        return Verdict::Drop(Closed::SendTimeout);
    }
    if let Some(closing) = closing {
        let quiet_by = idle.then_some(closing.since + CLOSE_GRACE);
        let drop_at = [quiet_by, closing.forced].into_iter().flatten().min();
        return match drop_at {
            Some(at) if now >= at => Verdict::Drop(closing.reason.into()),
            recheck => Verdict::Open { recheck: [recheck, unsent_until].into_iter().flatten().min() },
        };
    }
    if idle && !activity.used {
        // Never spoke (or is still trickling its first headers): nothing to drain.
        let silent_until = opened + limits.header_timeout;
        if stopped.is_some() {
            return Verdict::Drop(Closed::Shutdown);
        }
        if now >= silent_until {
            return Verdict::Drop(Closed::Silent);
        }
    }
    if let Some(stopped) = stopped {
        // An idle HTTP/1 keep-alive connection may have a request on the wire: keep
        // it a moment (its answer will say `Connection: close`). Everything else
        // closes now: HTTP/2 with GOAWAY, HTTP/1 after the answer in progress.
        let drained_at = stopped + SHUTDOWN_DRAIN;
        return match idle && activity.http1 && now < drained_at {
            true => Verdict::Open { recheck: Some(drained_at) },
            false => Verdict::Close(CloseReason::Shutdown),
        };
    }
    let idle_until = match (idle, activity.last_ended) {
        (true, Some(ended)) => Some(ended + limits.idle_timeout),
        (true, None) => Some(opened + limits.header_timeout),
        (false, _) => None,
    };
    if idle_until.is_some_and(|at| now >= at) {
        return Verdict::Close(CloseReason::Idle);
    }
    let old_at = limits.max_age.map(|age| opened + age);
    if old_at.is_some_and(|at| now >= at) {
        return Verdict::Close(CloseReason::MaxAge);
    }
    Verdict::Open { recheck: [idle_until, old_at, unsent_until].into_iter().flatten().min() }
}

/// The connection's service: counts each request from its start to its response
/// body's end (a gRPC stream is in progress until it ends), and hands it the
/// connection's draining signal.
#[derive(Clone)]
struct Tracked<S> {
    inner: S,
    activity: Arc<watch::Sender<Activity>>,
    sends: Arc<Sends>,
    draining: CancellationToken,
    /// The connection's peer, handed to each request (`PeerAddr`).
    peer: std::net::IpAddr,
}

/// The answers of one connection that handed hyper bytes it has not yet sent (hyper
/// asks a body for its next frame only once the previous one is on its way): since
/// when each has waited, the oldest reported in [`Activity::unsent_since`].
struct Sends {
    activity: Arc<watch::Sender<Activity>>,
    next: AtomicU64,
    waiting: Mutex<HashMap<u64, Instant>>,
}

impl Sends {
    fn set(&self, body: u64, since: Option<Instant>) {
        let mut waiting = self.waiting.lock().expect("never poisoned: no panics under it");
        match since {
            Some(at) => waiting.insert(body, at),
            None => waiting.remove(&body),
        };
        let oldest = waiting.values().min().copied();
        self.activity.send_if_modified(|a| {
            let changed = a.unsent_since != oldest;
            a.unsent_since = oldest;
            changed
        });
    }
}

/// One request in progress on a connection, until dropped.
struct InProgress(Arc<watch::Sender<Activity>>);

impl InProgress {
    fn begin(activity: &Arc<watch::Sender<Activity>>, http1: bool) -> InProgress {
        activity.send_modify(|a| {
            a.in_progress += 1;
            a.used = true;
            a.http1 |= http1;
        });
        InProgress(activity.clone())
    }
}

impl Drop for InProgress {
    fn drop(&mut self) {
        self.0.send_modify(|a| {
            a.in_progress -= 1;
            a.last_ended = Some(Instant::now());
        });
    }
}

impl<S, B> hyper::service::Service<Request<Incoming>> for Tracked<S>
where
    S: hyper::service::Service<Request<Incoming>, Response = Response<B>>,
    S::Future: Send + 'static,
{
    type Response = Response<TrackedBody<B>>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn call(&self, mut request: Request<Incoming>) -> Self::Future {
        request.extensions_mut().insert(ConnectionDraining(self.draining.clone()));
        request.extensions_mut().insert(crate::peer_uploads::PeerAddr(self.peer));
        let http1 = request.version() < hyper::Version::HTTP_2;
        let in_progress = InProgress::begin(&self.activity, http1);
        let response = self.inner.call(request);
        let (draining, sends) = (self.draining.clone(), self.sends.clone());
        Box::pin(async move {
            let mut response = response.await?;
            if http1 && draining.is_cancelled() {
                // Closing after this answer: say so, or a keep-alive client sends its
                // next request into a socket that is about to close.
                let close = hyper::header::HeaderValue::from_static("close");
                response.headers_mut().insert(hyper::header::CONNECTION, close);
            }
            // Handed to hyper: it asks for the first frame once the client has room for it
            // (HTTP/2 waits for window before it asks at all).
            let id = sends.next.fetch_add(1, Ordering::Relaxed);
            sends.set(id, Some(Instant::now()));
            Ok(response.map(|body| TrackedBody { body, id, sends, _in_progress: in_progress }))
        })
    }
}

/// A response body that keeps its request counted in progress until it is done, and
/// reports when it handed hyper bytes that its client has not taken yet.
pub(crate) struct TrackedBody<B> {
    body: B,
    id: u64,
    sends: Arc<Sends>,
    _in_progress: InProgress,
}

impl<B> Drop for TrackedBody<B> {
    fn drop(&mut self) {
        self.sends.set(self.id, None);
    }
}

impl<B: Body + Unpin> Body for TrackedBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<B::Data>, B::Error>>> {
        let polled = Pin::new(&mut self.body).poll_frame(cx);
        // Asked again: what it handed before is on its way. A frame handed now waits
        // until the next ask.
        let handed =
            matches!(&polled, Poll::Ready(Some(Ok(frame))) if frame.data_ref().is_some_and(|d| d.has_remaining()));
        self.sends.set(self.id, handed.then(Instant::now));
        polled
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

    fn limits() -> ConnectionLimits {
        ConnectionLimits {
            max_connections: 4,
            header_timeout: Duration::from_secs(2),
            idle_timeout: Duration::from_secs(10),
            max_age: Some(Duration::from_secs(100)),
            max_age_grace: Duration::from_secs(5),
            send_timeout: Duration::from_secs(10),
            http2: Http2Limits {
                max_concurrent_streams: 8,
                max_header_list_size: 16 << 10,
                keep_alive_interval: Duration::from_secs(20),
                keep_alive_timeout: Duration::from_secs(10),
            },
        }
    }

    fn secs(t0: Instant, s: u64) -> Instant {
        t0 + Duration::from_secs(s)
    }

    const BUSY: Activity = Activity { in_progress: 1, last_ended: None, used: true, http1: false, unsent_since: None };

    #[test]
    fn a_connection_that_never_begins_a_request_is_dropped_at_the_header_timeout() {
        let t0 = Instant::now();
        let silent = Activity::default();
        assert_eq!(
            verdict(t0, silent, None, None, secs(t0, 1), &limits()),
            Verdict::Open { recheck: Some(secs(t0, 2)) }
        );
        assert_eq!(verdict(t0, silent, None, None, secs(t0, 2), &limits()), Verdict::Drop(Closed::Silent));
        // At shutdown there is nothing to wait for.
        assert_eq!(
            verdict(t0, silent, None, Some(secs(t0, 1)), secs(t0, 1), &limits()),
            Verdict::Drop(Closed::Shutdown)
        );
    }

    #[test]
    fn an_idle_connection_closes_gracefully_then_is_dropped() {
        let t0 = Instant::now();
        let idle =
            Activity { in_progress: 0, last_ended: Some(secs(t0, 3)), used: true, http1: true, unsent_since: None };
        assert_eq!(
            verdict(t0, idle, None, None, secs(t0, 12), &limits()),
            Verdict::Open { recheck: Some(secs(t0, 13)) }
        );
        assert_eq!(verdict(t0, idle, None, None, secs(t0, 13), &limits()), Verdict::Close(CloseReason::Idle));
        let closing = Some(Closing { since: secs(t0, 13), forced: None, reason: CloseReason::Idle });
        let grace_end = secs(t0, 13) + CLOSE_GRACE;
        assert_eq!(
            verdict(t0, idle, closing, None, secs(t0, 13), &limits()),
            Verdict::Open { recheck: Some(grace_end) }
        );
        assert_eq!(verdict(t0, idle, closing, None, grace_end, &limits()), Verdict::Drop(Closed::Idle));
    }

    #[test]
    fn a_request_in_progress_is_never_idle_and_finishes_at_shutdown() {
        let t0 = Instant::now();
        assert_eq!(
            verdict(t0, BUSY, None, None, secs(t0, 50), &limits()),
            Verdict::Open { recheck: Some(secs(t0, 100)) }
        );
        assert_eq!(
            verdict(t0, BUSY, None, Some(secs(t0, 50)), secs(t0, 50), &limits()),
            Verdict::Close(CloseReason::Shutdown)
        );
        let closing = Some(Closing { since: secs(t0, 50), forced: None, reason: CloseReason::Shutdown });
        assert_eq!(
            verdict(t0, BUSY, closing, Some(secs(t0, 50)), secs(t0, 500), &limits()),
            Verdict::Open { recheck: None }
        );
    }

    #[test]
    fn at_shutdown_an_idle_http1_connection_waits_a_moment_for_a_request_on_the_wire() {
        let t0 = Instant::now();
        let stop = secs(t0, 20);
        let drained = stop + SHUTDOWN_DRAIN;
        let idle_h1 =
            Activity { in_progress: 0, last_ended: Some(secs(t0, 19)), used: true, http1: true, unsent_since: None };
        assert_eq!(verdict(t0, idle_h1, None, Some(stop), stop, &limits()), Verdict::Open { recheck: Some(drained) });
        assert_eq!(verdict(t0, idle_h1, None, Some(stop), drained, &limits()), Verdict::Close(CloseReason::Shutdown));
        // A request arriving meanwhile is answered, then the connection closes.
        let busy_h1 = Activity { in_progress: 1, ..idle_h1 };
        assert_eq!(verdict(t0, busy_h1, None, Some(stop), stop, &limits()), Verdict::Close(CloseReason::Shutdown));
        // HTTP/2 has GOAWAY: it closes at once.
        let idle_h2 = Activity { http1: false, ..idle_h1 };
        assert_eq!(verdict(t0, idle_h2, None, Some(stop), stop, &limits()), Verdict::Close(CloseReason::Shutdown));
    }

    #[test]
    fn an_old_connection_is_closed_and_dropped_after_the_grace_even_when_busy() {
        let t0 = Instant::now();
        assert_eq!(verdict(t0, BUSY, None, None, secs(t0, 100), &limits()), Verdict::Close(CloseReason::MaxAge));
        let closing = Some(Closing { since: secs(t0, 100), forced: Some(secs(t0, 105)), reason: CloseReason::MaxAge });
        assert_eq!(
            verdict(t0, BUSY, closing, None, secs(t0, 104), &limits()),
            Verdict::Open { recheck: Some(secs(t0, 105)) }
        );
        assert_eq!(verdict(t0, BUSY, closing, None, secs(t0, 105), &limits()), Verdict::Drop(Closed::MaxAge));
        let unlimited = ConnectionLimits { max_age: None, ..limits() };
        assert_eq!(verdict(t0, BUSY, None, None, secs(t0, 10_000), &unlimited), Verdict::Open { recheck: None });
    }

    #[test]
    fn an_answer_its_client_does_not_take_drops_the_connection_at_the_send_timeout() {
        let t0 = Instant::now();
        let stuck = Activity { unsent_since: Some(secs(t0, 3)), ..BUSY };
        assert_eq!(
            verdict(t0, stuck, None, None, secs(t0, 5), &limits()),
            Verdict::Open { recheck: Some(secs(t0, 13)) }
        );
        assert_eq!(verdict(t0, stuck, None, None, secs(t0, 13), &limits()), Verdict::Drop(Closed::SendTimeout));
        // A graceful close (say, at shutdown) waits for the stream, so the stuck answer
        // is still bounded by the send timeout.
        let closing = Some(Closing { since: secs(t0, 4), forced: None, reason: CloseReason::Shutdown });
        assert_eq!(
            verdict(t0, stuck, closing, Some(secs(t0, 4)), secs(t0, 5), &limits()),
            Verdict::Open { recheck: Some(secs(t0, 13)) }
        );
        assert_eq!(
            verdict(t0, stuck, closing, Some(secs(t0, 4)), secs(t0, 13), &limits()),
            Verdict::Drop(Closed::SendTimeout)
        );
    }
}
