//! The byte budget (--max-inflight-bytes) against a real server: uploads beyond it are
//! refused at once with 503 + Retry-After, smaller requests still get through, and the
//! server's memory stays bounded by it under concurrent maximum-size uploads.

mod common;

use std::time::{Duration, Instant};

use common::{fixture, metric, Server};
use reqwest::Client;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const MIB: usize = 1 << 20;

async fn inflight_bytes(client: &Client, server: &Server) -> f64 {
    let text = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    metric(&text, "effloc_inflight_bytes").expect("effloc_inflight_bytes")
}

/// Starts an upload of `len` bytes and sends only its first MiB: the server holds
/// the reservation for the whole body while it waits for the rest.
async fn held_upload(server: &Server, len: usize) -> TcpStream {
    let mut socket = TcpStream::connect(server.http).await.unwrap();
    let head =
        format!("POST /v1/relocalize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: {len}\r\n\r\n");
    socket.write_all(head.as_bytes()).await.unwrap();
    // A refused upload is answered before its body is read: the write may then fail.
    let _ = socket.write_all(&vec![0u8; MIB]).await;
    socket
}

#[tokio::test(flavor = "multi_thread")]
async fn uploads_beyond_the_budget_are_refused_at_once_and_small_ones_still_served() {
    let server =
        Server::start(&["--max-body-bytes", &(8 * MIB).to_string(), "--max-inflight-bytes", &(44 * MIB).to_string()]);
    server.wait_ready().await;
    let client = Client::new();
    // Five 8 MiB uploads fit in 44 MiB; the sixth does not.
    let mut held = Vec::new();
    for _ in 0..5 {
        held.push(held_upload(&server, 8 * MIB).await);
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    while inflight_bytes(&client, &server).await < (40 * MIB) as f64 {
        assert!(Instant::now() < deadline, "the held uploads were never reserved");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut refused = held_upload(&server, 8 * MIB).await;
    let mut answer = vec![0u8; 4096];
    let started = Instant::now();
    let n = tokio::time::timeout(Duration::from_secs(5), refused.read(&mut answer)).await.expect("answered").unwrap();
    let text = String::from_utf8_lossy(&answer[..n]);
    assert!(text.starts_with("HTTP/1.1 503") && text.to_ascii_lowercase().contains("retry-after"), "{text}");
    assert!(text.contains("memory budget"), "{text}");
    println!("refused in {:?}", started.elapsed());
    // A frame of 36 KB (and its decoded 1.2 MB) fits in what is left.
    let r = client
        .post(server.url("/v1/relocalize"))
        .header("content-type", "image/jpeg")
        .body(fixture("street_640x480_q75.jpg"));
    assert_eq!(r.send().await.unwrap().status(), 200);
    drop(held);
    let deadline = Instant::now() + Duration::from_secs(10);
    while inflight_bytes(&client, &server).await != 0.0 {
        assert!(Instant::now() < deadline, "reservations were not given back");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// 24 concurrent 8 MiB uploads (192 MiB) against a 32 MiB budget: peak RSS grows by
/// about the budget, not by everything sent.
#[tokio::test(flavor = "multi_thread")]
async fn concurrent_maximum_size_uploads_keep_memory_within_the_budget() {
    let budget = 32 * MIB;
    let server =
        Server::start(&["--max-body-bytes", &(8 * MIB).to_string(), "--max-inflight-bytes", &budget.to_string()]);
    server.wait_ready().await;
    let client = Client::new();
    let r = client
        .post(server.url("/v1/relocalize"))
        .header("content-type", "image/jpeg")
        .body(fixture("street_640x480_q75.jpg"));
    assert_eq!(r.send().await.unwrap().status(), 200);
    let (_, peak_before) = server.memory();
    let mut junk = vec![0u8; 8 * MIB];
    junk[..3].copy_from_slice(&[0xFF, 0xD8, 0xFF]); // a JPEG's first bytes, then nothing decodable
    let uploads: Vec<_> = (0..24)
        .map(|_| {
            let (client, url, body) = (Client::new(), server.url("/v1/relocalize"), junk.clone());
            tokio::spawn(async move {
                let r = client.post(url).header("content-type", "image/jpeg").body(body).send().await;
                r.map(|r| r.status().as_u16()).unwrap_or(0)
            })
        })
        .collect();
    let mut statuses = Vec::new();
    for upload in uploads {
        statuses.push(upload.await.unwrap());
    }
    let (_, peak_after) = server.memory();
    let grew = peak_after.saturating_sub(peak_before) as usize;
    let refused = statuses.iter().filter(|s| **s == 503 || **s == 0).count();
    println!("statuses {statuses:?}; peak RSS grew by {} MiB (budget {} MiB)", grew / MIB, budget / MIB);
    // Undecodable (400) or, from its header, 0x0 (422); refused (503, or the connection
    // closed while the body was still being sent: 0).
    assert!(statuses.iter().all(|s| [400, 422, 503, 0].contains(s)), "{statuses:?}");
    assert!(refused > 0, "nothing was refused: the budget did not bind");
    // The budget, plus hyper's and the allocator's own buffers.
    assert!(grew <= budget + 48 * MIB, "peak RSS grew by {} MiB", grew / MIB);
    assert_eq!(inflight_bytes(&client, &server).await, 0.0);
}
