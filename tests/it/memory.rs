//! The byte budget (--max-inflight-bytes) against a real server: uploads beyond it are
//! refused at once with 503 + Retry-After, smaller requests still get through, and the
//! server's memory stays bounded by it under concurrent maximum-size uploads.

use crate::common;

use std::time::{Duration, Instant};

use common::{fixture, metric, Server};
use reqwest::Client;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

const MIB: usize = 1 << 20;

/// A server for the tests of the byte budget, which send every upload from this one
/// address: the per-address bounds (tested by their own tests below) are lifted.
fn budget_server(args: &[&str]) -> Server {
    let mut all = args.to_vec();
    all.extend(["--max-uploads-per-peer", "0", "--max-upload-bytes-per-peer", "0"]);
    Server::start(&all)
}

async fn inflight_bytes(client: &Client, server: &Server) -> f64 {
    let text = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    metric(&text, "effloc_inflight_bytes").expect("effloc_inflight_bytes")
}

/// Waits (10 s at most) until admitted requests hold at least `bytes` of the budget.
async fn wait_until_reserved(client: &Client, server: &Server, bytes: usize, otherwise: &str) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while inflight_bytes(client, server).await < bytes as f64 {
        assert!(Instant::now() < deadline, "{otherwise}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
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

/// Sends `count` uploads of `body` at once, each on its own client; their statuses
/// (0: the connection closed before an answer).
async fn concurrent_uploads(server: &Server, count: usize, content_type: &'static str, body: &[u8]) -> Vec<u16> {
    let uploads: Vec<_> = (0..count)
        .map(|_| {
            let (client, url, body) = (Client::new(), server.url("/v1/relocalize"), body.to_vec());
            tokio::spawn(async move {
                let r = client.post(url).header("content-type", content_type).body(body).send().await;
                r.map(|r| r.status().as_u16()).unwrap_or(0)
            })
        })
        .collect();
    let mut statuses = Vec::new();
    for upload in uploads {
        statuses.push(upload.await.unwrap());
    }
    statuses
}

#[tokio::test(flavor = "multi_thread")]
async fn uploads_beyond_the_budget_are_refused_at_once_and_small_ones_still_served() {
    let server =
        budget_server(&["--max-body-bytes", &(8 * MIB).to_string(), "--max-inflight-bytes", &(44 * MIB).to_string()]);
    server.wait_ready().await;
    let client = Client::new();
    // Five 8 MiB uploads fit in 44 MiB; the sixth does not.
    let mut held = Vec::new();
    for _ in 0..5 {
        held.push(held_upload(&server, 8 * MIB).await);
    }
    wait_until_reserved(&client, &server, 40 * MIB, "the held uploads were never reserved").await;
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
        budget_server(&["--max-body-bytes", &(8 * MIB).to_string(), "--max-inflight-bytes", &budget.to_string()]);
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
    let statuses = concurrent_uploads(&server, 24, "image/jpeg", &junk).await;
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

/// 48 uploads of a 16-megapixel PNG, in rounds, whose requests time out mid-decode: the decodes
/// keep their places and bytes until they end, so no more run than
/// --preprocess-workers, peak RSS grows by about the budget, the blocking pool does not
/// pile up threads, and the next normal request is answered.
#[tokio::test(flavor = "multi_thread")]
async fn abandoned_decodes_keep_their_place_and_bytes_until_they_end() {
    let budget = 256 * MIB;
    let server = budget_server(&[
        "--max-inflight-bytes",
        &budget.to_string(),
        "--request-timeout-ms",
        "40",
        "--preprocess-workers",
        "2",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    let frame = || client.post(server.url("/v1/relocalize")).header("content-type", "image/jpeg");
    // 40 ms is tight for a normal frame too on a busy machine: a few tries, one 200.
    let answered = async || {
        for _ in 0..10 {
            if frame().body(fixture("street_640x480_q75.jpg")).send().await.unwrap().status() == 200 {
                return true;
            }
        }
        false
    };
    assert!(answered().await, "a normal frame was never answered 200");
    let (_, peak_before) = server.memory();
    let threads_before = server.threads();
    let big = common::grey_png(4000, 4000, 90);
    // 16 rounds of 3: each round is answered (past its deadline) while its decodes
    // still run, and the next round follows at once.
    let mut most_threads = 0;
    let mut statuses = Vec::new();
    for _ in 0..16 {
        statuses.extend(concurrent_uploads(&server, 3, "image/png", &big).await);
        most_threads = most_threads.max(server.threads());
    }
    // The abandoned decodes finish on their own: wait until every byte is back.
    let deadline = Instant::now() + Duration::from_secs(30);
    while inflight_bytes(&client, &server).await != 0.0 {
        most_threads = most_threads.max(server.threads());
        assert!(Instant::now() < deadline, "the decodes' bytes were never given back");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let (_, peak_after) = server.memory();
    let grew = peak_after.saturating_sub(peak_before) as usize;
    println!(
        "statuses {statuses:?}; peak RSS grew by {} MiB (budget {} MiB); threads {threads_before} -> at most {most_threads}",
        grew / MIB,
        budget / MIB
    );
    // Past the deadline or over the budget (503), or the body itself late under the
    // 40 ms deadline (408); none dropped or failed.
    assert!(statuses.iter().all(|s| [200, 408, 503].contains(s)), "{statuses:?}");
    assert!(grew <= budget + 64 * MIB, "peak RSS grew by {} MiB", grew / MIB);
    assert!(most_threads <= threads_before + 4, "threads {threads_before} -> {most_threads}");
    assert!(answered().await, "after the abandoned decodes, a normal frame was never answered 200");
}

/// 64 clients declare 4 MiB bodies and send a byte a second, holding a 256 MiB
/// budget: each is ended with 408 once it falls below --min-upload-rate (after its
/// first second), so a normal client is answered 200 within seconds, not after the
/// 10 s request timeout.
#[tokio::test(flavor = "multi_thread")]
async fn trickled_uploads_give_their_bytes_back_and_others_are_answered() {
    let server =
        budget_server(&["--max-body-bytes", &(4 * MIB).to_string(), "--max-inflight-bytes", &(256 * MIB).to_string()]);
    server.wait_ready().await;
    let client = Client::new();
    let started = Instant::now();
    let tricklers: Vec<_> = (0..64)
        .map(|_| {
            let addr = server.http;
            tokio::spawn(async move {
                let mut socket = TcpStream::connect(addr).await.unwrap();
                let head = format!(
                    "POST /v1/relocalize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\n\r\n",
                    4 * MIB
                );
                socket.write_all(head.as_bytes()).await.unwrap();
                let mut answer = vec![0u8; 4096];
                for _ in 0..15 {
                    if socket.write_all(&[0xFF]).await.is_err() {
                        break;
                    }
                    if let Ok(read) = tokio::time::timeout(Duration::from_secs(1), socket.read(&mut answer)).await {
                        let n = read.unwrap_or(0);
                        return String::from_utf8_lossy(&answer[..n]).to_string();
                    }
                }
                String::new()
            })
        })
        .collect();
    wait_until_reserved(&client, &server, 200 * MIB, "the trickled uploads were never reserved").await;
    let frame = || client.post(server.url("/v1/relocalize")).header("content-type", "image/jpeg");
    let mut refused = 0;
    let answered_after = loop {
        match frame().body(fixture("street_640x480_q75.jpg")).send().await.unwrap().status().as_u16() {
            200 => break started.elapsed(),
            503 => refused += 1,
            other => panic!("a normal client got {other}"),
        }
        assert!(started.elapsed() < Duration::from_secs(5), "no normal client answered within 5 s of the trickle");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let mut answers = Vec::new();
    for trickler in tricklers {
        answers.push(trickler.await.unwrap());
    }
    let slow = answers.iter().filter(|a| a.starts_with("HTTP/1.1 408") && a.contains("body_too_slow")).count();
    println!("a normal client answered 200 after {answered_after:?} ({refused} refused first); {slow} of 64 tricklers got 408");
    // (The wait above saw the budget held; under load the first tricklers may already
    // have been cut by then, so `refused` can be 0.)
    assert!(answered_after < Duration::from_secs(4), "{answered_after:?}");
    assert!(slow >= 60, "{slow} of 64 tricklers got 408 body_too_slow: {:?}", &answers[..3]);
}

/// 16-bit PNGs cost 6 bytes a pixel decoded, plus the 8-bit copy: 24 concurrent
/// 12-megapixel ones against a 256 MiB budget keep peak RSS growth within the budget
/// (plus the allocator's slack), because each reserves what its decode holds (at 4
/// bytes a pixel, as before, five decoded at once and RSS grew by 451 MiB).
#[tokio::test(flavor = "multi_thread")]
async fn costly_image_kinds_reserve_what_they_cost() {
    let budget = 256 * MIB;
    // Eight decoding places: the budget, not the places, must be what binds.
    let server = budget_server(&["--max-inflight-bytes", &budget.to_string(), "--preprocess-workers", "8"]);
    server.wait_ready().await;
    let (width, height) = (4000u32, 3000u32);
    let rgb16 = image::ImageBuffer::from_fn(width, height, |x, y| {
        // Flat 200-pixel tiles: compresses to a small body, decodes at full cost.
        image::Rgb([(x / 200 * 3000) as u16, (y / 200 * 4000) as u16, 30_000])
    });
    let mut png = Vec::new();
    image::DynamicImage::ImageRgb16(rgb16)
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let client = Client::new();
    let frame = || client.post(server.url("/v1/relocalize")).header("content-type", "image/jpeg");
    assert_eq!(frame().body(fixture("street_640x480_q75.jpg")).send().await.unwrap().status(), 200);
    let (_, peak_before) = server.memory();
    let statuses = concurrent_uploads(&server, 24, "image/png", &png).await;
    let (_, peak_after) = server.memory();
    let grew = peak_after.saturating_sub(peak_before) as usize;
    println!(
        "24 x {width}x{height} RGB16 PNG ({} KiB each): statuses {statuses:?}; peak RSS grew by {} MiB (budget {} MiB)",
        png.len() / 1024,
        grew / MIB,
        budget / MIB
    );
    assert!(statuses.iter().all(|s| [200, 503].contains(s)), "{statuses:?}");
    assert!(statuses.contains(&200), "none was served: {statuses:?}");
    assert!(grew <= budget + 48 * MIB, "peak RSS grew by {} MiB", grew / MIB);
}

/// A client whose upload is refused before its body is read, and that goes on sending
/// it, reads the 503: the server lingers, reading and dropping what still comes,
/// before it closes, so no reset destroys the answer on the way.
#[tokio::test(flavor = "multi_thread")]
async fn a_refused_upload_still_reads_its_answer() {
    let server =
        budget_server(&["--max-body-bytes", &(8 * MIB).to_string(), "--max-inflight-bytes", &(16 * MIB).to_string()]);
    server.wait_ready().await;
    let client = Client::new();
    let _held = [held_upload(&server, 8 * MIB).await, held_upload(&server, 8 * MIB).await];
    wait_until_reserved(&client, &server, 16 * MIB, "the held uploads were never reserved").await;
    // reqwest, like most clients, sends the whole body before it reads the answer,
    // and reports a reset instead of the answer if its writes fail.
    let body = vec![0u8; 8 * MIB];
    let mut answers = Vec::new();
    for _ in 0..20 {
        let r =
            Client::new().post(server.url("/v1/relocalize")).header("content-type", "image/jpeg").body(body.clone());
        answers.push(match r.send().await {
            Ok(r) => r.status().to_string(),
            Err(error) => format!("error: {error:?}"),
        });
    }
    let read = answers.iter().filter(|a| a.starts_with("503")).count();
    println!(
        "{read} of 20 refused uploads read their 503; the others: {:?}",
        answers.iter().filter(|a| !a.starts_with("503")).collect::<Vec<_>>()
    );
    assert_eq!(read, 20, "{answers:?}");
}

/// The review's PNG: 32 x 32 pixels, a ~400 kB colour profile (iCCP) that inflates to
/// 400 MiB of zeros. Four at once, 256 MiB budget: the review measured RSS +1.1 GiB and
/// a normal frame held 2.7 s (the decoder inflated the profile on the request's async
/// task, up to the image crate's 512 MiB limit). Now the header comes from IHDR and the
/// profile is cut out before decoding: every upload is answered and the peak RSS barely moves.
#[tokio::test(flavor = "multi_thread")]
async fn png_colour_profiles_are_never_inflated() {
    use std::io::Write as _;
    let budget = 256 * MIB;
    let server = budget_server(&["--max-inflight-bytes", &budget.to_string()]);
    server.wait_ready().await;
    let mut plain = Vec::new();
    image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8 * 7, y as u8 * 5, 77]))
        .write_to(&mut std::io::Cursor::new(&mut plain), image::ImageFormat::Png)
        .unwrap();
    let mut zlib = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
    let zeros = vec![0u8; MIB];
    for _ in 0..400 {
        zlib.write_all(&zeros).unwrap();
    }
    let mut data = b"profile\0\0".to_vec();
    data.extend_from_slice(&zlib.finish().unwrap());
    let mut crc = flate2::Crc::new();
    crc.update(b"iCCP");
    crc.update(&data);
    let mut bomb = plain[..33].to_vec(); // signature + IHDR
    bomb.extend_from_slice(&(data.len() as u32).to_be_bytes());
    bomb.extend_from_slice(b"iCCP");
    bomb.extend_from_slice(&data);
    bomb.extend_from_slice(&crc.sum().to_be_bytes());
    bomb.extend_from_slice(&plain[33..]);
    assert!(bomb.len() < MIB, "{} bytes", bomb.len());
    let (_, peak_before) = server.memory();
    let started = Instant::now();
    let statuses = concurrent_uploads(&server, 4, "image/png", &bomb).await;
    let took = started.elapsed();
    let normal = Client::new()
        .post(server.url("/v1/relocalize"))
        .header("content-type", "image/jpeg")
        .body(fixture("street_640x480_q75.jpg"))
        .send()
        .await
        .unwrap()
        .status();
    let (_, peak_after) = server.memory();
    let grew = peak_after.saturating_sub(peak_before) as usize;
    println!("statuses {statuses:?} in {took:?}; peak RSS grew by {} MiB; a normal frame then: {normal}", grew / MIB);
    assert_eq!(statuses, vec![200; 4]);
    assert_eq!(normal, 200);
    // 400 MiB of profile, four times over, would show; the pixels are 12 kB.
    assert!(grew <= 64 * MIB, "peak RSS grew by {} MiB", grew / MIB);
}

/// A gRPC call on its own raw HTTP/2 connection that declares a `declared`-byte
/// Relocalize message and sends `sent` bytes of it; its grpc-status once it ends, and
/// when (`None` when the 20 s the test allows ran out).
async fn partial_grpc_call(
    server: &Server,
    declared: usize,
    sent: usize,
) -> tokio::task::JoinHandle<Option<(String, Instant)>> {
    let socket = TcpStream::connect(server.grpc).await.unwrap();
    let (client, connection) = h2::client::handshake(socket).await.expect("h2 handshake");
    tokio::spawn(async move {
        let _ = connection.await;
    });
    let addr = server.grpc;
    tokio::spawn(async move {
        let mut client = client.ready().await.ok()?;
        let call = http::Request::post(format!("http://{addr}/effloc.v1.Relocalizer/Relocalize"))
            .header("content-type", "application/grpc")
            .header("te", "trailers")
            .body(())
            .unwrap();
        let (response, mut body) = client.send_request(call, false).ok()?;
        let mut message = vec![0u8];
        message.extend_from_slice(&(declared as u32).to_be_bytes());
        // Field 1 (image), length-delimited, then zeros: the message never completes.
        message.extend_from_slice(&[0x0a]);
        message.resize(5 + sent, 0);
        body.reserve_capacity(message.len());
        let _ = body.send_data(bytes::Bytes::from(message), false);
        let status = tokio::time::timeout(Duration::from_secs(20), async move {
            let response = response.await.ok()?;
            let text = |v: &http::HeaderValue| v.to_str().unwrap().to_string();
            if let Some(status) = response.headers().get("grpc-status") {
                return Some(text(status));
            }
            let mut received = response.into_body();
            while let Some(chunk) = received.data().await {
                let _ = received.flow_control().release_capacity(chunk.ok()?.len());
            }
            received.trailers().await.ok()?.and_then(|t| t.get("grpc-status").map(text))
        })
        .await
        .ok()??;
        let _keep_sending_side_open = body;
        Some((status, Instant::now()))
    })
}

/// 24 gRPC calls, each declaring a 12 MiB message and sending half of it, against a
/// 64 MiB budget: what fits is reserved at each message's prefix and the rest is
/// refused at once (before tonic buffers a byte of it), so peak RSS grows by about the
/// budget. (Before, tonic buffered every message outside the budget: the review's 64
/// such calls grew a 256 MiB-budget server by ~400 MiB.)
#[tokio::test(flavor = "multi_thread")]
async fn grpc_messages_are_paid_for_before_they_are_read() {
    let budget = 64 * MIB;
    let server = budget_server(&[
        "--max-body-bytes",
        &(12 * MIB).to_string(),
        "--max-inflight-bytes",
        &budget.to_string(),
        "--request-timeout-ms",
        "3000",
    ]);
    server.wait_ready().await;
    let client = Client::new();
    let (_, peak_before) = server.memory();
    let started = Instant::now();
    let mut calls = Vec::new();
    for _ in 0..24 {
        calls.push(partial_grpc_call(&server, 12 * MIB, 6 * MIB).await);
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    let held = inflight_bytes(&client, &server).await as usize;
    let mut statuses = Vec::new();
    for call in calls {
        statuses.push(call.await.unwrap().map(|(status, at)| (status, at - started)));
    }
    let (_, peak_after) = server.memory();
    let grew = peak_after.saturating_sub(peak_before) as usize;
    println!(
        "held {} MiB of a {} MiB budget; statuses {statuses:?}; peak RSS grew by {} MiB",
        held / MIB,
        budget / MIB,
        grew / MIB
    );
    assert!(held <= budget, "{held} bytes held");
    // Refused at their prefix: the over-budget answer (UNAVAILABLE), within a second;
    // the ones that fit end at the request timeout (their messages never complete).
    let refused = statuses.iter().flatten().filter(|(s, at)| s == "14" && *at < Duration::from_secs(2)).count();
    assert!(refused >= 24 - budget / (12 * MIB), "{statuses:?}");
    assert!(
        statuses.iter().all(|s| s.as_ref().is_some_and(|(code, _)| ["14", "4"].contains(&code.as_str()))),
        "{statuses:?}"
    );
    assert!(grew <= budget + 64 * MIB, "peak RSS grew by {} MiB", grew / MIB);
    assert_eq!(inflight_bytes(&client, &server).await, 0.0);
    // Refused before the handler ran, and counted all the same.
    let text = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let counted =
        metric(&text, r#"effloc_requests_total{endpoint="Relocalize",protocol="grpc",scene="",status="UNAVAILABLE"}"#);
    let unavailable = statuses.iter().flatten().filter(|(s, _)| s == "14").count();
    assert_eq!(counted, Some(unavailable as f64), "{text}");
}

/// A gRPC message that trickles is held to the minimum upload rate, as HTTP bodies are:
/// 4 MiB declared, 100 bytes sent, then nothing: ended DEADLINE_EXCEEDED after the
/// 1 s grace, well before the 10 s request timeout, and its reservation is given back.
#[tokio::test(flavor = "multi_thread")]
async fn a_trickling_grpc_message_is_ended_at_the_minimum_upload_rate() {
    let server = Server::start(&["--request-timeout-ms", "10000"]);
    server.wait_ready().await;
    let client = Client::new();
    let started = Instant::now();
    let call = partial_grpc_call(&server, 4 * MIB, 100).await;
    wait_until_reserved(&client, &server, 4 * MIB, "the message was not reserved at its prefix").await;
    let (status, at) = call.await.unwrap().expect("the call was answered");
    let took = at - started;
    println!("a trickling gRPC message: grpc-status {status} after {took:?}");
    assert_eq!(status, "4", "DEADLINE_EXCEEDED");
    assert!(took >= Duration::from_millis(900) && took < Duration::from_secs(4), "{took:?}");
    assert_eq!(inflight_bytes(&client, &server).await, 0.0);
}

/// A unary gRPC call whose scene's queue is full is refused at its message's prefix
/// (UNAVAILABLE `overloaded`), as HTTP refuses such an upload from its headers: with
/// `--queue-capacity 2` held by two HTTP uploads, a call declaring 12 MiB that sends
/// 100 bytes is answered at once and reserves nothing.
#[tokio::test(flavor = "multi_thread")]
async fn a_grpc_call_to_a_full_queue_is_refused_at_its_prefix() {
    use tokio::io::AsyncWriteExt;
    let server = Server::start(&["--queue-capacity", "2", "--max-body-bytes", &(12 * MIB).to_string()]);
    server.wait_ready().await;
    let client = Client::new();
    let head = "POST /v1/relocalize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: 1048576\r\n\r\n";
    let mut uploading = Vec::new();
    for _ in 0..2 {
        let mut socket = TcpStream::connect(server.http).await.unwrap();
        socket.write_all(head.as_bytes()).await.unwrap();
        socket.write_all(&[0xFF, 0xD8]).await.unwrap();
        uploading.push(socket);
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let text = client.get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
        if metric(&text, r#"effloc_admitted_requests{scene="fixture"}"#) == Some(2.0) {
            break;
        }
        assert!(Instant::now() < deadline, "the uploads were never admitted:\n{text}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let held = inflight_bytes(&client, &server).await;
    let started = Instant::now();
    let (status, at) = partial_grpc_call(&server, 12 * MIB, 100).await.await.unwrap().expect("answered");
    let took = at - started;
    println!("a gRPC call to a full queue: grpc-status {status} after {took:?}");
    assert_eq!(status, "14", "UNAVAILABLE");
    assert!(took < Duration::from_millis(500), "{took:?}: read before it was refused?");
    assert_eq!(inflight_bytes(&client, &server).await, held, "the refused call reserved bytes");
    drop(uploading);
}

/// Opens an HTTP upload from `source` (a loopback address of its own) that declares
/// `declared` bytes and sends two: it holds a queue place and its reservation until the
/// minimum upload rate ends it.
async fn slow_upload_from(server: &Server, source: &str, declared: usize) -> TcpStream {
    use tokio::io::AsyncWriteExt;
    let socket = tokio::net::TcpSocket::new_v4().unwrap();
    socket.bind(format!("{source}:0").parse().unwrap()).unwrap();
    let mut stream = socket.connect(server.http).await.unwrap();
    let head = format!(
        "POST /v1/relocalize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: {declared}\r\n\r\n"
    );
    stream.write_all(head.as_bytes()).await.unwrap();
    stream.write_all(&[0xFF, 0xD8]).await.unwrap();
    stream
}

/// A normal frame from `source` (another loopback address): its status and time.
async fn frame_from(server: &Server, source: &str) -> (u16, Duration) {
    let client = Client::builder().local_address(Some(source.parse().unwrap())).build().unwrap();
    let started = Instant::now();
    let request = client.post(server.url("/v1/relocalize")).header("content-type", "image/jpeg");
    let r = request.body(fixture("street_640x480_q75.jpg")).send().await.unwrap();
    (r.status().as_u16(), started.elapsed())
}

/// How many of the slow uploads were refused 429 (answered at once; the others are
/// answered 408 only at the upload rate's cut).
async fn refused_at_once(slow: &mut [TcpStream]) -> usize {
    let mut refused = 0;
    for stream in slow {
        if status_of(stream, Duration::from_millis(20)).await == Some(429) {
            refused += 1;
        }
    }
    refused
}

/// The status line of whatever the server answered on `stream` within `limit`.
async fn status_of(stream: &mut TcpStream, limit: Duration) -> Option<u16> {
    use tokio::io::AsyncReadExt;
    let mut answer = vec![0u8; 2048];
    let n = tokio::time::timeout(limit, stream.read(&mut answer)).await.ok()?.ok()?;
    std::str::from_utf8(&answer[..n]).ok()?.split_whitespace().nth(1)?.parse().ok()
}

/// One peer opening 16 slow uploads against a queue of 16: at `--max-uploads-per-peer
/// 4`, 12 are refused 429 at once and a client at another address is answered 200;
/// unbounded (0), the slow peer holds the whole queue and that client gets 503.
#[tokio::test(flavor = "multi_thread")]
async fn one_peer_cannot_hold_every_upload_place() {
    let mut outcomes = Vec::new();
    for per_peer in ["4", "0"] {
        let server = Server::start(&["--queue-capacity", "16", "--max-uploads-per-peer", per_peer]);
        server.wait_ready().await;
        let mut slow = Vec::new();
        for _ in 0..16 {
            slow.push(slow_upload_from(&server, "127.0.0.1", MIB).await);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        // Within the 1 s the minimum upload rate gives a body before it ends it.
        let (status, took) = frame_from(&server, "127.0.0.2").await;
        let refused = refused_at_once(&mut slow).await;
        println!(
            "--max-uploads-per-peer {per_peer}: 16 slow uploads from one address, {refused} refused 429; \
             a client at another address: {status} in {took:?}"
        );
        outcomes.push((refused, status));
        drop(slow);
    }
    assert_eq!(outcomes[0], (12, 200), "bounded: 4 places for the slow peer, the other client served");
    assert_eq!(outcomes[1], (0, 503), "unbounded: the slow peer held the queue");
}

/// Three slow clients, each opening 8 uploads declaring 16 MiB, against a 256 MiB
/// budget: each address may have a quarter of it arriving (the default), so 4 of each
/// are admitted, 4 refused 429, and a client at a fourth address is served; with the
/// share unbounded, the slow clients hold the whole budget and that client gets 503.
#[tokio::test(flavor = "multi_thread")]
async fn a_few_slow_clients_cannot_hold_the_whole_budget() {
    let mut outcomes = Vec::new();
    for share in [None, Some("0")] {
        let mut args = vec![
            "--max-inflight-bytes".to_string(),
            (256 * MIB).to_string(),
            "--max-body-bytes".to_string(),
            (16 * MIB).to_string(),
        ];
        if let Some(share) = share {
            args.extend(["--max-upload-bytes-per-peer".to_string(), share.to_string()]);
        }
        let server = Server::start(&args.iter().map(String::as_str).collect::<Vec<_>>());
        server.wait_ready().await;
        let mut slow = Vec::new();
        for peer in ["127.0.0.1", "127.0.0.2", "127.0.0.3"] {
            for _ in 0..8 {
                slow.push(slow_upload_from(&server, peer, 16 * MIB).await);
            }
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
        let client = Client::new();
        let held = inflight_bytes(&client, &server).await as usize;
        let (status, took) = frame_from(&server, "127.0.0.9").await;
        let refused = refused_at_once(&mut slow).await;
        println!(
            "share {}: 24 slow 16 MiB uploads from 3 addresses, {refused} refused 429, {} MiB held of 256; \
             a client at a fourth address: {status} in {took:?}",
            share.unwrap_or("default (a quarter)"),
            held / MIB
        );
        outcomes.push((refused, status));
        drop(slow);
    }
    assert_eq!(outcomes[0], (12, 200), "a quarter each: 4 uploads of 16 MiB per address");
    assert_eq!(outcomes[1].1, 503, "unbounded: the slow clients held the budget");
}

/// gRPC relocalizations count against the same per-peer places: with 4, a fifth
/// half-sent call from the address is refused RESOURCE_EXHAUSTED at once.
#[tokio::test(flavor = "multi_thread")]
async fn grpc_uploads_share_the_peer_s_places() {
    let server = Server::start(&["--max-uploads-per-peer", "4", "--request-timeout-ms", "3000"]);
    server.wait_ready().await;
    let started = Instant::now();
    let mut calls = Vec::new();
    for _ in 0..5 {
        calls.push(partial_grpc_call(&server, MIB, 100).await);
        tokio::time::sleep(Duration::from_millis(30)).await;
    }
    let mut statuses = Vec::new();
    for call in calls {
        statuses.push(call.await.unwrap().map(|(status, at)| (status, at - started)));
    }
    println!("5 half-sent gRPC calls at 4 places a peer: {statuses:?}");
    let exhausted: Vec<_> = statuses.iter().flatten().filter(|(s, _)| s == "8").collect();
    assert_eq!(exhausted.len(), 1, "{statuses:?}");
    assert!(exhausted[0].1 < Duration::from_millis(500), "{statuses:?}");
    let text = Client::new().get(server.url("/metrics")).send().await.unwrap().text().await.unwrap();
    let counted = metric(
        &text,
        r#"effloc_requests_total{endpoint="Relocalize",protocol="grpc",scene="",status="RESOURCE_EXHAUSTED"}"#,
    );
    assert_eq!(counted, Some(1.0), "{text}");
}
