//! Open-loop overload: 3 x capacity for 30 s, and SIGTERM in the middle.

use std::path::Path;
use std::time::Duration;

use crate::common::*;

/// One request of the open-loop run: when it was sent, how long it took, what came back
/// (0: no HTTP answer: connection refused or reset).
struct Sent {
    at: Duration,
    latency: Duration,
    status: u16,
}

/// Sends POSTs of the benchmark frame at `rate` per second for `seconds`, each on its
/// own schedule whatever the server does (open loop: wrk's closed loop would slow down
/// with the server and never overload it). `during(elapsed)` runs every 100 ms.
fn open_loop(addr: &str, rate: f64, seconds: f64, mut during: impl FnMut(Duration)) -> Vec<Sent> {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let body = bytes::Bytes::from(std::fs::read(FRAME).expect("the benchmark frame"));
    runtime.block_on(async move {
        let client = reqwest::Client::builder().pool_max_idle_per_host(256).build().unwrap();
        let url = format!("http://{addr}/v1/relocalize");
        let started = tokio::time::Instant::now();
        let count = (rate * seconds) as usize;
        let (results_tx, mut results_rx) = tokio::sync::mpsc::unbounded_channel();
        let mut next_tick = started;
        for i in 0..count {
            let due = started + Duration::from_secs_f64(i as f64 / rate);
            if due >= next_tick {
                during(started.elapsed());
                next_tick += Duration::from_millis(100);
            }
            tokio::time::sleep_until(due).await;
            let (client, url, body, tx) = (client.clone(), url.clone(), body.clone(), results_tx.clone());
            tokio::spawn(async move {
                let sent = tokio::time::Instant::now();
                let response = client.post(&url).header("content-type", "image/jpeg").body(body).send().await;
                let status = match response {
                    Ok(r) => {
                        let status = r.status().as_u16();
                        let _ = r.bytes().await;
                        status
                    }
                    Err(_) => 0,
                };
                let _ = tx.send(Sent { at: sent - started, latency: sent.elapsed(), status });
            });
        }
        drop(results_tx);
        let mut all = Vec::with_capacity(count);
        while let Some(sent) = results_rx.recv().await {
            all.push(sent);
        }
        all
    })
}

fn percentile_ms(latencies: &mut [f64], p: f64) -> f64 {
    if latencies.is_empty() {
        return f64::NAN;
    }
    latencies.sort_by(|a, b| a.partial_cmp(b).unwrap());
    latencies[((latencies.len() as f64 - 1.0) * p).round() as usize]
}

/// Open-loop overload: 3 x the measured capacity for 30 s, then again with SIGTERM
/// halfway. Returns markdown.
pub fn overload(effloc: &Path) -> String {
    eprintln!("[bench] overload: capacity (closed loop, c=16)");
    let server = start_effloc(effloc, &[]);
    wait_for(&server.addr, "/readyz", "effloc");
    wrk(&server.addr, 16, 2);
    let capacity = wrk(&server.addr, 16, 8).rps;
    let rate = 3.0 * capacity;
    eprintln!("[bench] overload: {rate:.0} req/s offered (3 x {capacity:.1}) for 30 s");
    let pid = server.pid();
    let mut peak_rss = 0f64;
    let sent = open_loop(&server.addr, rate, 30.0, |_| peak_rss = peak_rss.max(rss_mib(pid).0));
    drop(server);
    let count = |status: u16| sent.iter().filter(|s| s.status == status).count();
    let mut ok: Vec<f64> = sent.iter().filter(|s| s.status == 200).map(|s| s.latency.as_secs_f64() * 1e3).collect();
    let mut refused: Vec<f64> =
        sent.iter().filter(|s| s.status == 503).map(|s| s.latency.as_secs_f64() * 1e3).collect();
    let other = sent.len() - count(200) - count(503);
    let mut md = format!(
        "## Open-loop overload\n\nMachine: {}. `scripts/bench.sh --overload-only`: the trained default model with the \
         default flags; capacity measured closed-loop (wrk, c=16, 8 s): **{capacity:.1} req/s**. Then requests of the \
         1280x960 q90 frame sent at a fixed **{rate:.0} req/s (3 x capacity) for 30 s**, each on its own schedule \
         (the load generator runs on the same 2 cores).\n\n\
         | sent | 200 | 503 | other | 200 p50 / p99 | 503 p50 / p99 | peak RSS |\n|---:|---:|---:|---:|---:|---:|---:|\n\
         | {} | {} | {} | {other} | {:.0} / {:.0} ms | {:.1} / {:.1} ms | {peak_rss:.0} MiB |\n",
        machine(),
        sent.len(),
        count(200),
        count(503),
        percentile_ms(&mut ok, 0.5),
        percentile_ms(&mut ok, 0.99),
        percentile_ms(&mut refused, 0.5),
        percentile_ms(&mut refused, 0.99),
    );

    eprintln!("[bench] overload: again, with SIGTERM after 15 s");
    let server = start_effloc(effloc, &[]);
    wait_for(&server.addr, "/readyz", "effloc");
    let pid = server.pid();
    let mut signalled: Option<Duration> = None;
    let sent = open_loop(&server.addr, rate, 30.0, |elapsed| {
        if signalled.is_none() && elapsed >= Duration::from_secs(15) {
            // SAFETY: signalling our own child.
            unsafe { libc::kill(pid as libc::pid_t, libc::SIGTERM) };
            signalled = Some(elapsed);
        }
    });
    let exit = server.wait();
    let at = signalled.expect("SIGTERM was sent");
    let before: Vec<&Sent> = sent.iter().filter(|s| s.at < at).collect();
    let unanswered_before = before.iter().filter(|s| s.status == 0).count();
    let after = sent.len() - before.len();
    let answered_after = sent.iter().filter(|s| s.at >= at && s.status != 0).count();
    md += &format!(
        "\nWith SIGTERM 15 s in: of the {} requests sent before it, {} were answered 200, {} 503, and **{unanswered_before} \
         got no answer**; of the {after} sent after it, {answered_after} got an HTTP answer (503 shutting_down while \
         draining) and the rest found the port closed. Exit status: **{}**.\n",
        before.len(),
        before.iter().filter(|s| s.status == 200).count(),
        before.iter().filter(|s| s.status == 503).count(),
        exit.code().map_or("killed".to_string(), |c| c.to_string()),
    );
    md
}
