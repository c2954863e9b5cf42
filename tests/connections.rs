//! Slow and idle clients against a real server: trickled headers, idle keep-alive
//! connections and the connection cap.

mod common;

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
