//! Slow, idle and misbehaving clients against a real server: trickled headers, idle
//! keep-alive connections and the connection cap on HTTP/1; on HTTP/2 (h2c on the HTTP
//! port, gRPC) silent connections, advertised limits, half-sent messages, idle and
//! old connections.

use crate::common;

use std::time::{Duration, Instant};

use common::{fixture, Server};
use reqwest::Client;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const FRAME: &str = "street_640x480_q75.jpg";

async fn relocalize_ms(client: &Client, server: &Server) -> f64 {
    let started = Instant::now();
    let r = client
        .post(server.url("/v1/relocalize"))
        .header("content-type", "image/jpeg")
        .body(fixture(FRAME))
        .send()
        .await
        .expect("answered");
    assert_eq!(r.status(), 200);
    started.elapsed().as_secs_f64() * 1e3
}

fn median(mut xs: Vec<f64>) -> f64 {
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    xs[xs.len() / 2]
}

/// Reads until the server closes the socket; the time that took.
async fn time_until_closed(socket: &mut TcpStream, limit: Duration) -> Option<Duration> {
    let started = Instant::now();
    let mut buffer = [0u8; 1024];
    loop {
        match tokio::time::timeout(limit.saturating_sub(started.elapsed()), socket.read(&mut buffer)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return Some(started.elapsed()),
            Ok(Ok(_)) => continue,
            Err(_) => return None,
        }
    }
}

/// 300 clients send their headers one byte a second: a normal client is answered as
/// fast as before, and every trickler is disconnected at the header timeout.
#[tokio::test(flavor = "multi_thread")]
async fn trickling_clients_neither_slow_others_nor_stay_connected() {
    let server = Server::start(&["--header-timeout-ms", "2000"]);
    server.wait_ready().await;
    let client = Client::new();
    relocalize_ms(&client, &server).await;
    let mut before = Vec::new();
    for _ in 0..7 {
        before.push(relocalize_ms(&client, &server).await);
    }
    let tricklers: Vec<_> = (0..300)
        .map(|_| {
            let addr = server.http;
            tokio::spawn(async move {
                let mut socket = TcpStream::connect(addr).await.expect("connect");
                let opened = Instant::now();
                let head = b"POST /v1/relocalize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n";
                for byte in head {
                    if socket.write_all(&[*byte]).await.is_err() {
                        break; // the server hung up: what we wait for
                    }
                    let mut probe = [0u8; 1];
                    match tokio::time::timeout(Duration::from_secs(1), socket.read(&mut probe)).await {
                        Ok(_) => break, // closed (or answered): the server is done with us
                        Err(_) => continue,
                    }
                }
                let closed = time_until_closed(&mut socket, Duration::from_secs(10)).await;
                closed.map(|_| opened.elapsed())
            })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut during = Vec::new();
    for _ in 0..7 {
        during.push(relocalize_ms(&client, &server).await);
    }
    let (before, during) = (median(before), median(during));
    println!("normal client: median {before:.1} ms before, {during:.1} ms beside 300 trickling connections");
    assert!(during < (3.0 * before).max(before + 100.0), "{during:.1} ms beside the tricklers vs {before:.1} ms");
    for trickler in tricklers {
        let held = trickler.await.unwrap().expect("a trickling connection was never closed");
        assert!(held >= Duration::from_millis(1500) && held < Duration::from_millis(5000), "closed after {held:?}");
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn an_idle_keep_alive_connection_is_closed_after_the_header_timeout() {
    let server = Server::start(&["--header-timeout-ms", "1000"]);
    server.wait_ready().await;
    let mut socket = TcpStream::connect(server.http).await.unwrap();
    socket.write_all(b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    let mut answer = [0u8; 512];
    let n = socket.read(&mut answer).await.unwrap();
    assert!(String::from_utf8_lossy(&answer[..n]).starts_with("HTTP/1.1 200"));
    // Kept alive, then idle: closed after about the timeout.
    let idle = time_until_closed(&mut socket, Duration::from_secs(5)).await.expect("never closed");
    assert!(idle >= Duration::from_millis(800) && idle < Duration::from_millis(3000), "closed after {idle:?}");
}

/// At the cap, a new connection waits (in the kernel's backlog) until one closes;
/// here the two open ones are idle, so the header timeout frees a place.
#[tokio::test(flavor = "multi_thread")]
async fn at_the_connection_cap_a_new_client_waits_for_a_place() {
    let server = Server::start(&["--max-connections", "2", "--header-timeout-ms", "1500"]);
    server.wait_ready().await;
    let holders = [TcpStream::connect(server.http).await.unwrap(), TcpStream::connect(server.http).await.unwrap()];
    tokio::time::sleep(Duration::from_millis(100)).await;
    let started = Instant::now();
    let waited = relocalize_ms(&Client::new(), &server).await;
    let elapsed = started.elapsed();
    println!("answered after {elapsed:?} at the cap ({waited:.0} ms)");
    assert!(elapsed >= Duration::from_millis(1000), "the cap did not hold: answered after {elapsed:?}");
    assert!(elapsed < Duration::from_millis(5000), "answered after {elapsed:?}");
    drop(holders);
}

/// The admin listener has connection places of its own: with the public listener's all
/// held, the probes there (where deploy/kubernetes points the kubelet) answer at once.
#[tokio::test(flavor = "multi_thread")]
async fn probes_on_the_admin_listener_answer_while_the_public_one_is_full() {
    let server =
        Server::start(&["--max-connections", "2", "--header-timeout-ms", "5000", "--admin-addr", "127.0.0.1:0"]);
    server.wait_ready().await;
    let holders = [TcpStream::connect(server.http).await.unwrap(), TcpStream::connect(server.http).await.unwrap()];
    tokio::time::sleep(Duration::from_millis(100)).await;
    let client = Client::new();
    let public = client.get(server.url("/livez")).timeout(Duration::from_millis(1000)).send().await;
    assert!(public.is_err(), "the public listener had a place: {public:?}");
    for path in ["/livez", "/readyz"] {
        let started = Instant::now();
        let r = client.get(server.admin_url(path)).timeout(Duration::from_millis(1000)).send().await.unwrap();
        assert_eq!(r.status(), 200, "{path}");
        println!("admin {path} answered in {:?} with the public listener full", started.elapsed());
        assert!(started.elapsed() < Duration::from_millis(500), "{path}: {:?}", started.elapsed());
    }
    drop(holders);
}

// --- HTTP/2: h2c on the HTTP port, and the gRPC port -------------------------------

const PREFACE: &[u8] = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n";
/// An empty SETTINGS frame: what a client sends right after the preface.
const EMPTY_SETTINGS: [u8; 9] = [0, 0, 0, 4, 0, 0, 0, 0, 0];

/// Opens a connection that sends the HTTP/2 preface and its SETTINGS, then idles.
async fn preface_only(addr: std::net::SocketAddr) -> TcpStream {
    let mut socket = TcpStream::connect(addr).await.unwrap();
    socket.write_all(PREFACE).await.unwrap();
    socket.write_all(&EMPTY_SETTINGS).await.unwrap();
    socket
}

/// The server's first SETTINGS frame on `socket` (after our preface), as (id, value).
async fn server_settings(socket: &mut TcpStream) -> Vec<(u16, u32)> {
    let mut head = [0u8; 9];
    tokio::time::timeout(Duration::from_secs(5), socket.read_exact(&mut head)).await.expect("SETTINGS").unwrap();
    assert_eq!(head[3], 4, "the server's first frame is SETTINGS");
    let len = u32::from_be_bytes([0, head[0], head[1], head[2]]) as usize;
    let mut payload = vec![0u8; len];
    socket.read_exact(&mut payload).await.unwrap();
    payload
        .chunks(6)
        .map(|e| (u16::from_be_bytes([e[0], e[1]]), u32::from_be_bytes([e[2], e[3], e[4], e[5]])))
        .collect()
}

const SETTINGS_MAX_CONCURRENT_STREAMS: u16 = 0x3;
const SETTINGS_MAX_HEADER_LIST_SIZE: u16 = 0x6;

/// Four h2c connections that sent only the preface hold a cap of four: each is closed
/// after the header timeout, and a probe waiting behind them is then answered.
#[tokio::test(flavor = "multi_thread")]
async fn idle_h2c_connections_at_the_cap_are_closed_and_a_probe_is_then_answered() {
    let server = Server::start(&["--max-connections", "4", "--header-timeout-ms", "1500"]);
    server.wait_ready().await;
    let opened = Instant::now();
    let mut idle = Vec::new();
    for _ in 0..4 {
        idle.push(preface_only(server.http).await);
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let probe = tokio::spawn({
        let url = server.url("/livez");
        async move {
            let r = tokio::time::timeout(Duration::from_secs(10), Client::new().get(url).send()).await;
            r.expect("the probe was never answered").expect("probe").status().as_u16()
        }
    });
    for mut socket in idle {
        let closed =
            time_until_closed(&mut socket, Duration::from_secs(10)).await.expect("an idle h2c socket stayed open");
        let held = opened.elapsed();
        assert!(closed > Duration::ZERO && held >= Duration::from_millis(1200), "closed after {held:?}");
        assert!(held < Duration::from_millis(5000), "closed after {held:?}");
    }
    assert_eq!(probe.await.unwrap(), 200);
    println!("4 idle h2c connections closed, probe answered after {:?}", opened.elapsed());
}

/// Four h2c clients that never read their answers (a stream window of 0) hold a cap of
/// four connections only for the send timeout: each is dropped then, a probe waiting
/// behind them is answered, and the closes are counted by reason. (Before the send
/// timeout, 32 such connections held a 32-connection cap for 39 s.)
#[tokio::test(flavor = "multi_thread")]
async fn clients_that_never_read_their_answers_are_dropped_at_the_send_timeout() {
    let server = Server::start(&["--max-connections", "4", "--send-timeout-ms", "1000"]);
    server.wait_ready().await;
    let opened = Instant::now();
    let mut stuck = Vec::new();
    for _ in 0..4 {
        let socket = TcpStream::connect(server.http).await.unwrap();
        let (mut client, connection) = h2::client::Builder::new()
            .initial_window_size(0)
            .handshake::<_, bytes::Bytes>(socket)
            .await
            .expect("h2c handshake");
        let closed = tokio::spawn(async move {
            let _ = connection.await;
            Instant::now()
        });
        let request = http::Request::get(format!("http://{}/livez", server.http)).body(()).unwrap();
        let (response, _) = client.send_request(request, true).expect("request sent");
        stuck.push((client, response, closed));
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    let probe = tokio::spawn({
        let url = server.url("/livez");
        async move {
            let r = tokio::time::timeout(Duration::from_secs(10), Client::new().get(url).send()).await;
            (r.expect("the probe was never answered").expect("probe").status().as_u16(), Instant::now())
        }
    });
    let (status, answered) = probe.await.unwrap();
    assert_eq!(status, 200);
    let waited = answered - opened;
    println!("probe answered {waited:?} after 4 connections that read nothing took the cap");
    assert!(waited < Duration::from_secs(5), "the probe waited {waited:?}");
    for (_client, _response, closed) in stuck {
        let closed =
            tokio::time::timeout(Duration::from_secs(10), closed).await.expect("a stuck connection stayed open");
        let held = closed.unwrap() - opened;
        assert!(held >= Duration::from_millis(900) && held < Duration::from_secs(5), "dropped after {held:?}");
    }
    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    let counted = common::metric(&metrics, r#"effloc_connections_closed_total{listener="http",reason="send_timeout"}"#);
    assert_eq!(counted, Some(4.0), "{metrics}");
}

#[tokio::test(flavor = "multi_thread")]
async fn http2_advertises_its_stream_and_header_list_limits() {
    let server = Server::start(&["--http2-max-concurrent-streams", "7"]);
    for addr in [server.grpc, server.http] {
        let mut socket = preface_only(addr).await;
        let settings = server_settings(&mut socket).await;
        println!("{addr}: {settings:?}");
        assert!(settings.contains(&(SETTINGS_MAX_CONCURRENT_STREAMS, 7)), "{addr}: {settings:?}");
        assert!(settings.contains(&(SETTINGS_MAX_HEADER_LIST_SIZE, 16 << 10)), "{addr}: {settings:?}");
    }
}

/// A gRPC connection that says nothing, or only the preface, is closed after the
/// header timeout.
#[tokio::test(flavor = "multi_thread")]
async fn silent_grpc_connections_are_closed_after_the_header_timeout() {
    let server = Server::start(&["--header-timeout-ms", "1000"]);
    let opened = Instant::now();
    let mut mute = TcpStream::connect(server.grpc).await.unwrap();
    let mut preface = preface_only(server.grpc).await;
    for (what, socket) in [("no bytes", &mut mute), ("the preface only", &mut preface)] {
        let closed = time_until_closed(socket, Duration::from_secs(10)).await;
        closed.unwrap_or_else(|| panic!("a gRPC connection that sent {what} stayed open"));
        let closed = opened.elapsed();
        println!("{what}: closed {closed:?} after opening");
        assert!(closed >= Duration::from_millis(700) && closed < Duration::from_millis(4000), "{what}: {closed:?}");
    }
}

/// A raw HTTP/2 connection to the gRPC port, and a task that says when it closed.
async fn h2_connection(
    addr: std::net::SocketAddr,
) -> (h2::client::SendRequest<bytes::Bytes>, tokio::task::JoinHandle<Instant>) {
    let socket = TcpStream::connect(addr).await.unwrap();
    let (client, connection) = h2::client::handshake(socket).await.expect("h2 handshake");
    let closed = tokio::spawn(async move {
        let _ = connection.await;
        Instant::now()
    });
    (client, closed)
}

fn grpc_call(addr: std::net::SocketAddr, method: &str) -> http::Request<()> {
    http::Request::post(format!("http://{addr}{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(())
        .unwrap()
}

/// The grpc-status of a response: in its headers (trailers-only) or its trailers.
async fn grpc_status(response: http::Response<h2::RecvStream>) -> Option<String> {
    let text = |v: &http::HeaderValue| v.to_str().unwrap().to_string();
    if let Some(status) = response.headers().get("grpc-status") {
        return Some(text(status));
    }
    let mut body = response.into_body();
    while let Some(chunk) = body.data().await {
        let chunk = chunk.ok()?;
        let _ = body.flow_control().release_capacity(chunk.len());
    }
    body.trailers().await.ok()?.and_then(|t| t.get("grpc-status").map(text))
}

/// A unary call and a stream whose message stops half-way are both ended with
/// DEADLINE_EXCEEDED within the request timeout (plus its small margin), and a
/// normal call is answered beside them.
#[tokio::test(flavor = "multi_thread")]
async fn a_half_sent_grpc_message_is_ended_within_the_request_timeout() {
    let server = Server::start(&["--request-timeout-ms", "1000"]);
    server.wait_ready().await;
    let (client, _) = h2_connection(server.grpc).await;
    // A message that declares 100 kB and sends 10 bytes of it.
    let mut half = vec![0u8, 0, 1, 0x86, 0xa0];
    half.extend_from_slice(&[0x0a, 8, 1, 2, 3, 4, 5, 6, 7, 8]);
    let mut calls = Vec::new();
    for method in ["/effloc.v1.Relocalizer/Relocalize", "/effloc.v1.Relocalizer/RelocalizeStream"] {
        let mut client = client.clone().ready().await.unwrap();
        let (response, mut body) = client.send_request(grpc_call(server.grpc, method), false).unwrap();
        body.send_data(bytes::Bytes::from(half.clone()), false).unwrap();
        calls.push((method, Instant::now(), response, body));
    }
    let mut normal =
        effloc::api::grpc::pb::relocalizer_client::RelocalizerClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
    let frame = effloc::api::grpc::pb::RelocalizeRequest { image: fixture(FRAME), ..Default::default() };
    normal.relocalize(frame).await.expect("a normal call beside the stalled ones");
    for (method, sent, response, _body) in calls {
        let ended = tokio::time::timeout(Duration::from_secs(5), async {
            let response = response.await.expect("a response");
            grpc_status(response).await
        })
        .await
        .unwrap_or_else(|_| panic!("{method}: a half-sent message was held past 5 s"));
        let took = sent.elapsed();
        println!("{method}: grpc-status {ended:?} after {took:?}");
        assert_eq!(ended.as_deref(), Some("4"), "{method}: DEADLINE_EXCEEDED");
        assert!(took >= Duration::from_millis(800) && took < Duration::from_millis(2500), "{method}: {took:?}");
    }
}

/// RelocalizeStream calls whose client never reads (a stream window of 0) while sending
/// frames: their connection is dropped at the send timeout, so the decoding and queue
/// places their frozen answers held come back, and a normal call is answered.
#[tokio::test(flavor = "multi_thread")]
async fn grpc_streams_that_never_read_their_answers_are_dropped_at_the_send_timeout() {
    use prost::Message as _;
    let server = Server::start(&["--send-timeout-ms", "1000"]);
    server.wait_ready().await;
    let socket = TcpStream::connect(server.grpc).await.unwrap();
    let (client, connection) =
        h2::client::Builder::new().initial_window_size(0).handshake::<_, bytes::Bytes>(socket).await.unwrap();
    let closed = tokio::spawn(async move {
        let _ = connection.await;
        Instant::now()
    });
    let message =
        effloc::api::grpc::pb::RelocalizeRequest { image: fixture(FRAME), ..Default::default() }.encode_to_vec();
    let mut framed = vec![0u8];
    framed.extend_from_slice(&(message.len() as u32).to_be_bytes());
    framed.extend_from_slice(&message);
    let opened = Instant::now();
    let mut streams = Vec::new();
    for _ in 0..4 {
        let mut client = client.clone().ready().await.unwrap();
        let call = grpc_call(server.grpc, "/effloc.v1.Relocalizer/RelocalizeStream");
        let (response, mut body) = client.send_request(call, false).unwrap();
        for _ in 0..8 {
            body.reserve_capacity(framed.len());
            body.send_data(bytes::Bytes::from(framed.clone()), false).unwrap();
        }
        streams.push((response, body));
    }
    let closed = tokio::time::timeout(Duration::from_secs(10), closed).await.expect("the connection stayed open");
    let held = closed.unwrap() - opened;
    println!("4 streams of 8 frames, never read: dropped after {held:?}");
    assert!(held >= Duration::from_millis(900) && held < Duration::from_secs(5), "dropped after {held:?}");
    let mut normal =
        effloc::api::grpc::pb::relocalizer_client::RelocalizerClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
    let frame = effloc::api::grpc::pb::RelocalizeRequest { image: fixture(FRAME), ..Default::default() };
    let started = Instant::now();
    normal.relocalize(frame).await.expect("a normal call after them");
    assert!(started.elapsed() < Duration::from_secs(2), "a normal call waited {:?}", started.elapsed());
    let metrics = reqwest::get(server.url("/metrics")).await.unwrap().text().await.unwrap();
    let counted = common::metric(&metrics, r#"effloc_connections_closed_total{listener="grpc",reason="send_timeout"}"#);
    assert_eq!(counted, Some(1.0), "{metrics}");
}

/// After a call, a gRPC connection left idle is closed (GOAWAY) after the idle
/// timeout, and a tonic client simply reconnects for its next call.
#[tokio::test(flavor = "multi_thread")]
async fn an_idle_grpc_connection_is_closed_and_clients_reconnect() {
    let server = Server::start(&["--grpc-idle-timeout-ms", "1000"]);
    server.wait_ready().await;
    let (client, closed) = h2_connection(server.grpc).await;
    let mut client = client.ready().await.unwrap();
    let (response, mut body) =
        client.send_request(grpc_call(server.grpc, "/grpc.health.v1.Health/Check"), false).unwrap();
    body.send_data(bytes::Bytes::from_static(&[0, 0, 0, 0, 0]), true).unwrap();
    assert_eq!(grpc_status(response.await.unwrap()).await.as_deref(), Some("0"));
    let answered = Instant::now();
    drop(client);
    let closed = tokio::time::timeout(Duration::from_secs(10), closed).await.expect("an idle connection stayed open");
    let idle = closed.unwrap().duration_since(answered);
    println!("idle gRPC connection closed after {idle:?}");
    assert!(idle >= Duration::from_millis(800) && idle < Duration::from_millis(4000), "{idle:?}");

    let mut grpc =
        effloc::api::grpc::pb::relocalizer_client::RelocalizerClient::connect(format!("http://{}", server.grpc))
            .await
            .unwrap();
    let frame = || effloc::api::grpc::pb::RelocalizeRequest { image: fixture(FRAME), ..Default::default() };
    grpc.relocalize(frame()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(2500)).await;
    grpc.relocalize(frame()).await.expect("the client reconnected after the idle close");
}

/// At the maximum connection age a stream stops taking frames, answers the ones it
/// took and ends OK; the client's next call goes over a new connection.
#[tokio::test(flavor = "multi_thread")]
async fn at_the_maximum_connection_age_a_stream_ends_cleanly_and_the_client_goes_on() {
    use effloc::api::grpc::pb::{relocalizer_client::RelocalizerClient, RelocalizeRequest};
    use futures::StreamExt;
    let server = Server::start(&["--grpc-max-connection-age-ms", "1500"]);
    server.wait_ready().await;
    let mut grpc = RelocalizerClient::connect(format!("http://{}", server.grpc)).await.unwrap();
    let (frames, incoming) = tokio::sync::mpsc::channel(4);
    let feeder = tokio::spawn(async move {
        for i in 0..200 {
            let frame = RelocalizeRequest { image: fixture(FRAME), frame_id: i.to_string(), ..Default::default() };
            if frames.send(frame).await.is_err() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    let started = Instant::now();
    let mut responses =
        grpc.relocalize_stream(tokio_stream::wrappers::ReceiverStream::new(incoming)).await.unwrap().into_inner();
    let mut answered = 0;
    let ended = tokio::time::timeout(Duration::from_secs(8), async {
        loop {
            match responses.next().await {
                Some(Ok(r)) => {
                    assert!(r.error.is_none(), "{r:?}");
                    assert_eq!(r.frame_id, answered.to_string(), "answers in order, none skipped");
                    answered += 1;
                }
                Some(Err(status)) => panic!("the stream failed instead of ending: {status}"),
                None => return,
            }
        }
    })
    .await;
    ended.expect("the stream outlived the connection's age");
    let lived = started.elapsed();
    println!("stream ended OK after {lived:?} and {answered} frames");
    assert!(lived >= Duration::from_millis(1300) && lived < Duration::from_millis(5000), "{lived:?}");
    assert!(answered >= 5, "{answered} frames");
    feeder.abort();
    // A call that races the GOAWAY can end CANCELLED / UNAVAILABLE: grpc-go and
    // grpc-java retry such a call transparently, tonic does not, so the client retries
    // once, as gRPC's guidance says for UNAVAILABLE. The retry must then succeed.
    let frame = || RelocalizeRequest { image: fixture(FRAME), ..Default::default() };
    if let Err(status) = grpc.relocalize(frame()).await {
        println!("the first call after the age raced the GOAWAY: {status}");
        assert!(matches!(status.code(), tonic::Code::Cancelled | tonic::Code::Unavailable), "{status}");
        grpc.relocalize(frame()).await.expect("the retry, over a new connection");
    }
}

/// SIGTERM while a kept-alive HTTP/1 connection is idle: a request its client sends
/// just after (on the wire as the server began to stop) is answered, with
/// `Connection: close`, not dropped; then the server exits cleanly.
#[tokio::test(flavor = "multi_thread")]
async fn at_sigterm_a_request_on_an_idle_keep_alive_connection_is_answered() {
    let mut server = Server::start(&[]);
    server.wait_ready().await;
    let mut socket = TcpStream::connect(server.http).await.unwrap();
    let probe = b"GET /livez HTTP/1.1\r\nHost: x\r\n\r\n";
    socket.write_all(probe).await.unwrap();
    let mut answer = [0u8; 1024];
    let n = socket.read(&mut answer).await.unwrap();
    let first = String::from_utf8_lossy(&answer[..n]).to_ascii_lowercase();
    assert!(first.starts_with("http/1.1 200") && !first.contains("connection: close"), "{first}");
    server.signal_terminate();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let sent = socket.write_all(probe).await;
    let mut text = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(5), socket.read_to_end(&mut text)).await;
    let text = String::from_utf8_lossy(&text).to_ascii_lowercase();
    println!("sent {sent:?}, read {read:?}: {text:?}");
    assert!(text.starts_with("http/1.1 "), "the request sent after SIGTERM got no answer: {text:?}");
    assert!(text.contains("connection: close"), "{text}");
    let status = server.wait_exit(Duration::from_secs(15));
    assert!(status.success(), "{status}");
}
