//! Cheaper poses: precision and decoding, each against its in-process ceiling and the
//! Python peer serving the same file.

use std::path::Path;

use crate::common::*;
use crate::Options;

/// One served configuration of the cheaper-poses comparison.
struct Config {
    name: &'static str,
    model: &'static str,
    flags: &'static [&'static str],
}

/// The trained scene model in fp32 and int8, exact and DCT-scaled decoding; each
/// against its in-process ceiling and the Python peer serving the same file; and the
/// shared intra-op pool (a lone request on both cores) against a one-thread pool at c=1.
/// Returns markdown.
pub fn cheaper_poses(effloc: &Path, o: &Options) -> String {
    const FP32: &str = "models/zoo/synthetic-room.onnx";
    const INT8: &str = "models/zoo/synthetic-room-int8.onnx";
    let configs = [
        Config { name: "fp32, exact decoding", model: FP32, flags: &["--jpeg-decoding", "exact"] },
        Config { name: "fp32, DCT-scaled decoding", model: FP32, flags: &["--jpeg-decoding", "dct-scaled"] },
        Config { name: "int8, exact decoding", model: INT8, flags: &["--jpeg-decoding", "exact"] },
        Config { name: "int8, DCT-scaled decoding", model: INT8, flags: &["--jpeg-decoding", "dct-scaled"] },
        Config {
            name: "fp32, exact, one-thread intra-op pool",
            model: FP32,
            flags: &["--jpeg-decoding", "exact", "--intra-threads", "1"],
        },
    ];
    let ceilings = [(FP32, ceiling(effloc, FP32)), (INT8, ceiling(effloc, INT8))];
    let ceiling_of = |c: &Config| {
        let r = &ceilings.iter().find(|(m, _)| *m == c.model).unwrap().1;
        if c.flags.contains(&"dct-scaled") {
            r.ceiling_dct_scaled
        } else {
            r.ceiling_exact
        }
    };
    let mut c1: Vec<Vec<Run>> = vec![Vec::new(); configs.len()];
    let mut c16: Vec<Vec<Run>> = vec![Vec::new(); configs.len()];
    let mut peer16: Vec<Vec<Run>> = vec![Vec::new(); 2];
    for round in 0..o.rounds {
        for (i, c) in configs.iter().enumerate() {
            let server = start_effloc_on(effloc, c.model, c.flags);
            wait_for(&server.addr, "/readyz", c.name);
            wrk(&server.addr, 4, 2); // warm the allocator and caches
            c1[i].push(wrk(&server.addr, 1, o.seconds));
            c16[i].push(wrk(&server.addr, 16, o.seconds));
            eprintln!(
                "[bench] round {round} {:<38} c=1 p50 {:6.1} ms   c=16 {:6.1} req/s p99 {:6.1} ms",
                c.name,
                c1[i].last().unwrap().p50_ms,
                c16[i].last().unwrap().rps,
                c16[i].last().unwrap().p99_ms
            );
        }
        for (j, model) in [FP32, INT8].iter().enumerate() {
            let peer = start_peer(model);
            wrk(&peer.addr, 4, 2);
            peer16[j].push(wrk(&peer.addr, 16, o.seconds));
            drop(peer);
            eprintln!("[bench] round {round} peer on {model}: c=16 {:6.1} req/s", peer16[j].last().unwrap().rps);
        }
    }
    let c1: Vec<Run> = c1.iter().map(|r| summarize(r)).collect();
    let c16: Vec<Run> = c16.iter().map(|r| summarize(r)).collect();
    let peer16: Vec<Run> = peer16.iter().map(|r| summarize(r)).collect();
    let mut md = String::from(
        "### Cheaper poses: precision and decoding, on the trained synthetic-room model\n\n\
         | configuration | in-process ceiling img/s | c=16 req/s | vs ceiling | c=16 p99 ms \
         | Python peer, same file, c=16 req/s | p99 ms | vs peer | c=1 p50 ms |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for (i, c) in configs.iter().enumerate() {
        let peer = &peer16[usize::from(c.model == INT8)];
        md.push_str(&format!(
            "| {} | {:.1} | {:.1} | {:.2} x | {:.1} | {:.1} | {:.1} | {:.2} x, p99 {:.2} x | {:.1} |
",
            c.name,
            ceiling_of(c),
            c16[i].rps,
            c16[i].rps / ceiling_of(c),
            c16[i].p99_ms,
            peer.rps,
            peer.p99_ms,
            c16[i].rps / peer.rps,
            c16[i].p99_ms / peer.p99_ms,
            c1[i].p50_ms
        ));
    }
    let fp32 = &ceilings[0].1;
    let pre_ms = fp32.preprocess.iter().find(|r| r.frame == "plaza_1280x960_q90.jpg").unwrap().exact_cpu_ms;
    let two_threads =
        fp32.inference.iter().find(|r| r.batch == 1 && r.intra_threads == 2 && !r.spinning).unwrap().wall_ms_per_batch;
    let best = (0..4).max_by(|&a, &b| c16[a].rps.partial_cmp(&c16[b].rps).unwrap()).unwrap();
    md.push_str(&format!(
        "\nc=1: p50 {:.1} ms with the shared two-thread pool vs {:.1} ms with one thread; preprocessing ({pre_ms:.1} ms) + \
         two-thread batch-1 inference ({two_threads:.1} ms) = {:.1} ms: {:.2} x.\n\
         Fastest at c=16: {} at {:.1} req/s = {:.2} x the fp32 peer (accuracy of each configuration: \
         `python -m effloc.tools.served_accuracy`, BENCHMARKS.md).\n",
        c1[0].p50_ms,
        c1[4].p50_ms,
        pre_ms + two_threads,
        c1[0].p50_ms / (pre_ms + two_threads),
        configs[best].name,
        c16[best].rps,
        c16[best].rps / peer16[0].rps
    ));
    for (model, report) in &ceilings {
        md.push_str(&format!(
            "
#### In-process ceiling of `{model}`

{}",
            report.markdown()
        ));
    }
    md
}
