//! The served benchmark: effloc and the Python peer (bench/peer) under the same
//! load, interleaved, against the in-process ceiling measured in the same run; and, one
//! module each, the scenarios that can also run alone (`--scenes-only`, ...).
//!
//!     scripts/bench.sh            (sets up, then: cargo bench --bench serving)
//!
//! Load: wrk (closed loop) POSTing a 1280x960 q90 frame at concurrency 1, 4, 16
//! and 64, each server in turn, for several rounds; the tables quote medians over
//! the rounds. Every server listens on ports the system chose. Prints markdown and,
//! with `--out FILE`, writes it there too.

mod cheaper;
mod common;
mod confidence;
mod memory;
mod overload;
mod refinement;
mod scenes;

use std::path::{Path, PathBuf};
use std::process::Command;

use clap::Parser;

use common::*;

const CONCURRENCY: [usize; 4] = [1, 4, 16, 64];

#[derive(Debug, Parser)]
#[command(name = "cargo bench --bench serving --", about = "The served benchmark (BENCHMARKS.md)")]
pub struct Options {
    /// Rounds per configuration; the tables quote medians over them.
    #[arg(long, default_value_t = 3)]
    pub rounds: usize,
    /// Seconds of load per run.
    #[arg(long, default_value_t = 8)]
    pub seconds: u64,
    /// Also write the markdown here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Only the cheaper-poses comparison.
    #[arg(long)]
    pub cheaper_only: bool,
    /// Only the model-repository measurements.
    #[arg(long)]
    pub scenes_only: bool,
    /// Only the open-loop overload run.
    #[arg(long)]
    pub overload_only: bool,
    /// Only how long a scene takes to load.
    #[arg(long)]
    pub loads_only: bool,
    /// Only what a scene costs per export (fp32, INT8, compact INT8) and session layout.
    #[arg(long)]
    pub memory_only: bool,
    /// Only the cost of the confidence: the default model with and without its scene index.
    #[arg(long)]
    pub confidence_only: bool,
    /// Only the cost of geometric refinement: the default model (with its map) with
    /// refinement on and off, and with its map stripped.
    #[arg(long)]
    pub refinement_only: bool,
    /// Another build's binary to compare the scenes, loads and refinement measurements with.
    #[arg(long)]
    pub baseline: Option<PathBuf>,
    /// Passed by `cargo bench`.
    #[arg(long, hide = true)]
    pub bench: bool,
}

fn main() {
    let o = Options::parse();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::env::set_current_dir(root).unwrap();
    let effloc = root.join("target/release/effloc");
    assert!(effloc.is_file(), "build first: cargo build --release (scripts/bench.sh does)");
    if o.cheaper_only
        || o.scenes_only
        || o.overload_only
        || o.confidence_only
        || o.loads_only
        || o.memory_only
        || o.refinement_only
    {
        let md = if o.loads_only {
            scenes::loads(&effloc, o.baseline.as_deref(), &o)
        } else if o.memory_only {
            memory::memory(&effloc, &o)
        } else if o.cheaper_only {
            cheaper::cheaper_poses(&effloc, &o)
        } else if o.confidence_only {
            confidence::confidence(&effloc, &o)
        } else if o.refinement_only {
            refinement::refinement(&effloc, o.baseline.as_deref(), &o)
        } else if o.scenes_only {
            scenes::scenes(&effloc, o.baseline.as_deref(), &o)
        } else {
            overload::overload(&effloc)
        };
        println!("{md}");
        if let Some(out) = o.out {
            if let Some(dir) = out.parent() {
                std::fs::create_dir_all(dir).expect("create --out's folder");
            }
            std::fs::write(&out, &md).expect("write --out");
        }
        return;
    }

    eprintln!("[bench] in-process ceiling");
    let ceiling_out = Command::new(&effloc).args(["bench", "--json"]).output().expect("effloc bench");
    assert!(ceiling_out.status.success(), "{}", String::from_utf8_lossy(&ceiling_out.stderr));
    let report: effloc::bench::CeilingReport = serde_json::from_slice(&ceiling_out.stdout).expect("ceiling JSON");
    let ceiling_md = report.markdown();

    eprintln!("[bench] starting effloc and the Python peer");
    // The regressed path, as the Python peer serves it (refinement has its own section).
    let server = start_effloc(&effloc, &["--jpeg-decoding", "exact", "--refine", "off"]);
    let peer = start_peer("models/effloc.onnx");
    wait_for(&server.addr, "/readyz", "effloc");

    let pid = server.pid();
    let mut effloc_runs: Vec<Vec<Run>> = vec![Vec::new(); CONCURRENCY.len()];
    let mut peer_runs: Vec<Vec<Run>> = vec![Vec::new(); CONCURRENCY.len()];
    let mut served = 0u64;
    let mut rss_checkpoints: Vec<(u64, f64)> = Vec::new();
    for round in 0..o.rounds {
        for (i, &c) in CONCURRENCY.iter().enumerate() {
            // Alternate who goes first: the machine's noise drifts.
            let order: [bool; 2] = if (round + i) % 2 == 0 { [true, false] } else { [false, true] };
            for is_effloc in order {
                let run = wrk(if is_effloc { &server.addr } else { &peer.addr }, c, o.seconds);
                eprintln!(
                    "[bench] round {round} c={c:<2} {:<6} {:6.1} req/s  p50 {:7.1} ms  p99 {:7.1} ms  errors {}",
                    if is_effloc { "effloc" } else { "peer" },
                    run.rps,
                    run.p50_ms,
                    run.p99_ms,
                    run.errors
                );
                if is_effloc {
                    served += run.requests;
                    rss_checkpoints.push((served, rss_mib(pid).0));
                    effloc_runs[i].push(run);
                } else {
                    peer_runs[i].push(run);
                }
            }
        }
    }
    // Soak: 10,000 more requests at c=16; RSS after the first and the tenth thousand.
    eprintln!("[bench] soak: 10,000 requests at c=16");
    let (mut soaked, mut rss_first_k, mut rss_tenth_k) = (0u64, None, 0.0);
    while soaked < 10_000 {
        soaked += wrk(&server.addr, 16, 10).requests;
        let rss = rss_mib(pid).0;
        if rss_first_k.is_none() && soaked >= 1000 {
            rss_first_k = Some((soaked, rss));
        }
        rss_tenth_k = rss;
    }
    let rss_first_k = rss_first_k.expect("at least 1000 requests");
    let (_, peak_rss) = rss_mib(pid);
    drop(server);

    // The opt-in DCT-scaled decoding, served the same way at c=16.
    let scaled_server = start_effloc(&effloc, &["--jpeg-decoding", "dct-scaled", "--refine", "off"]);
    wait_for(&scaled_server.addr, "/readyz", "effloc --jpeg-decoding dct-scaled");
    let mut scaled_runs = Vec::new();
    let mut peer_c16 = Vec::new();
    for _ in 0..o.rounds {
        scaled_runs.push(wrk(&scaled_server.addr, 16, o.seconds));
        peer_c16.push(wrk(&peer.addr, 16, o.seconds));
    }
    drop(scaled_server);
    drop(peer);
    let scaled = summarize(&scaled_runs);
    let peer_again = summarize(&peer_c16);

    let e: Vec<Run> = effloc_runs.iter().map(|r| summarize(r)).collect();
    let p: Vec<Run> = peer_runs.iter().map(|r| summarize(r)).collect();
    let ceiling_rps = report.ceiling_exact;
    let c16 = CONCURRENCY.iter().position(|&c| c == 16).unwrap();
    let pre_ms =
        report.preprocess.iter().find(|r| r.frame == "plaza_1280x960_q90.jpg").expect("1280x960 frame").exact_cpu_ms;
    let infer1_ms =
        report.inference.iter().find(|r| r.batch == 1 && r.intra_threads == 1).expect("batch 1").wall_ms_per_batch;
    let (low, high) = rss_checkpoints.iter().fold((f64::MAX, 0f64), |(lo, hi), (_, r)| (lo.min(*r), hi.max(*r)));

    let mut md = String::new();
    md.push_str(&format!(
        "Machine: {}. Model: `models/effloc.onnx` (EffLoc M5, 256x256). Frame: 1280x960 JPEG q90. \
                          {} rounds of {} s per server and concurrency, interleaved; medians over rounds.\n\n",
        machine(),
        o.rounds,
        o.seconds
    ));
    md.push_str("### Served over HTTP (wrk, closed loop)\n\n| concurrency | effloc req/s | p50 ms | p90 ms | p99 ms | errors | Python peer req/s | p50 ms | p90 ms | p99 ms | errors |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n");
    for (i, c) in CONCURRENCY.iter().enumerate() {
        md.push_str(&format!(
            "| {c} | {:.1} | {:.1} | {:.1} | {:.1} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {} |\n",
            e[i].rps,
            e[i].p50_ms,
            e[i].p90_ms,
            e[i].p99_ms,
            e[i].errors,
            p[i].rps,
            p[i].p50_ms,
            p[i].p90_ms,
            p[i].p99_ms,
            p[i].errors
        ));
    }
    let mark = |ok: bool| if ok { "met" } else { "not met" };
    let r_ceiling = e[c16].rps / ceiling_rps;
    let r_peer = e[c16].rps / p[c16].rps;
    let r_p99 = e[c16].p99_ms / p[c16].p99_ms;
    let r_p50 = e[0].p50_ms / (pre_ms + infer1_ms);
    let growth = rss_tenth_k - rss_first_k.1;
    md.push_str(&format!(
        "\nWith DCT-scaled decoding (`--jpeg-decoding dct-scaled`, the default since the cheaper-poses measurements), c=16: {:.1} req/s, p50 {:.1} ms, p99 {:.1} ms, {} errors; the Python peer in the same \
         interleaved runs: {:.1} req/s ({:.2} x).\n",
        scaled.rps, scaled.p50_ms, scaled.p99_ms, scaled.errors, peer_again.rps, scaled.rps / peer_again.rps));
    md.push_str(&format!(
        "\nMemory: peak RSS of effloc {peak_rss:.0} MiB; RSS between {low:.0} and {high:.0} MiB across the load levels above \
         (allocator high-water after the c=64 runs); soak at c=16 after the rounds: {:.1} MiB after {} requests, {:.1} MiB after {soaked}.\n\n",
        rss_first_k.1, rss_first_k.0, rss_tenth_k));
    md.push_str("### Targets\n\n| target | measured | verdict |\n| --- | --- | --- |\n");
    md.push_str(&format!(
        "| throughput at c=16 >= 0.9 x ceiling ({ceiling_rps:.1} img/s) | {:.1} req/s = {r_ceiling:.2} x | {} |\n",
        e[c16].rps,
        mark(r_ceiling >= 0.9)
    ));
    md.push_str(&format!("| throughput at c=16 >= 1.5 x Python peer | {:.2} x | {} |\n", r_peer, mark(r_peer >= 1.5)));
    md.push_str(&format!(
        "| p99 at c=16 <= 0.5 x Python peer's | {:.1} / {:.1} ms = {r_p99:.2} x | {} |\n",
        e[c16].p99_ms,
        p[c16].p99_ms,
        mark(r_p99 <= 0.5)
    ));
    md.push_str(&format!("| p50 at c=1 <= 1.1 x (preprocess {pre_ms:.1} + batch-1 inference {infer1_ms:.1} ms) | {:.1} ms = {r_p50:.2} x | {} |\n", e[0].p50_ms, mark(r_p50 <= 1.1)));
    md.push_str(&format!(
        "| RSS stable (soak: first vs tenth thousand requests) | {growth:+.1} MiB | {} |\n",
        mark(growth.abs() <= 0.02 * rss_first_k.1)
    ));
    md.push_str("\n### In-process ceiling\n\n");
    md.push_str(&ceiling_md);
    md.push('\n');
    md.push_str(&cheaper::cheaper_poses(&effloc, &o));
    md.push('\n');
    md.push_str(&scenes::scenes(&effloc, o.baseline.as_deref(), &o));
    md.push('\n');
    md.push_str(&overload::overload(&effloc));
    println!("{md}");
    if let Some(out) = o.out {
        std::fs::write(&out, &md).expect("write --out");
        eprintln!("[bench] wrote {}", out.display());
    }
}
