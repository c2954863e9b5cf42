//! What the confidence costs a served pose.

use std::path::Path;

use crate::common::*;
use crate::Options;

/// What the confidence costs a served pose: the default model with its scene index
/// against the same file with the index stripped (the service then answers no
/// confidence), interleaved, c=1 and c=16; and the search per frame from `effloc
/// bench`. Returns markdown.
pub fn confidence(effloc: &Path, o: &Options) -> String {
    const INDEXED: &str = "models/zoo/synthetic-room.onnx";
    const STRIPPED: &str = "target/bench/synthetic-room-no-index.onnx";
    let bytes = std::fs::read(INDEXED).expect("the default model");
    let (stripped, index) = effloc::onnx_metadata::split_off(&bytes, "effloc.index").expect("ONNX");
    assert!(!index.is_empty(), "{INDEXED} has no scene index");
    std::fs::create_dir_all("target/bench").expect("target/bench");
    std::fs::write(STRIPPED, stripped).expect("write the stripped model");
    let configs = [("with its scene index (confidence)", INDEXED), ("index stripped (no confidence)", STRIPPED)];
    let (mut c1, mut c16) = (vec![Vec::new(); 2], vec![Vec::new(); 2]);
    for round in 0..o.rounds {
        // Alternate who goes first: the machine's noise drifts.
        let order = if round % 2 == 0 { [0, 1] } else { [1, 0] };
        for i in order {
            let (name, model) = configs[i];
            let server = start_effloc_on(effloc, model, &[]);
            wait_for(&server.addr, "/readyz", name);
            wrk(&server.addr, 4, 2);
            c1[i].push(wrk(&server.addr, 1, o.seconds));
            c16[i].push(wrk(&server.addr, 16, o.seconds));
            eprintln!("[bench] round {round} {name:<36} c=16 {:6.1} req/s", c16[i].last().unwrap().rps);
        }
    }
    let c1: Vec<Run> = c1.iter().map(|r| summarize(r)).collect();
    let c16: Vec<Run> = c16.iter().map(|r| summarize(r)).collect();
    let mut md = format!(
        "### The confidence's cost\n\nMachine: {}. `scripts/bench.sh --confidence-only`: the default model served \
         with its defaults (DCT-scaled decoding), wrk POSTing the 1280x960 q90 frame, medians of {} rounds of {} s:\n\n\
         | model | c=16 req/s | vs no index | c=16 p50 / p99 ms | c=1 p50 ms |\n|---|---:|---:|---:|---:|\n",
        machine(),
        o.rounds,
        o.seconds
    );
    for (i, (name, _)) in configs.iter().enumerate() {
        md.push_str(&format!(
            "| {name} | {:.1} | {:.3} x | {:.1} / {:.1} | {:.1} |\n",
            c16[i].rps,
            c16[i].rps / c16[1].rps,
            c16[i].p50_ms,
            c16[i].p99_ms,
            c1[i].p50_ms
        ));
    }
    let report = ceiling(effloc, INDEXED);
    md.push_str("\nThe search per frame (`effloc bench`, one core, process CPU time):\n\n");
    md.push_str(
        "| index | frames | descriptor width | CPU us / frame | index MiB |\n| --- | --- | --- | --- | --- |\n",
    );
    for r in &report.confidence {
        md.push_str(&format!(
            "| {} | {} | {} | {:.1} | {:.1} |\n",
            r.index, r.frames, r.dim, r.cpu_us_per_frame, r.index_mib
        ));
    }
    md
}
