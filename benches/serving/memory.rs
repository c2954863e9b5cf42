//! What a scene costs, per export and session layout (`--memory-only`): RSS per added
//! scene (8 copies of a file under other scene names against 1, once each scene has
//! answered), and one scene's c=1 latency and c=16 throughput, for the zoo's fp32, INT8
//! and compact INT8 exports. fp32 with the lone-request session (the default: two
//! sessions reading the weights in place from one optimised model) and without
//! (`--lone-request-threads 0`: one session that owns its weights); INT8 has the one
//! session either way (`engine::session_layout`).

use std::path::Path;

use crate::common::*;
use crate::scenes::{scene_repository_of, start_and_touch, start_repository};
use crate::Options;

/// (label, file, whether the layouts differ: INT8 has one session whatever the flags)
const MODELS: [(&str, &str, bool); 3] = [
    ("fp32", "models/zoo/synthetic-room.onnx", true),
    (
        "INT8 (depthwise and the last stage float: the default INT8 export)",
        "models/zoo/synthetic-room-int8.onnx",
        false,
    ),
    (
        "INT8 compact (depthwise float only: `--keep-fp32 depthwise`)",
        "models/zoo/synthetic-room-int8-compact.onnx",
        false,
    ),
];

/// (label, the flags that choose it)
const LAYOUTS: [(&str, &[&str]); 2] = [
    ("defaults (fp32: two sessions sharing the weights; INT8: one owning them)", &[]),
    ("`--lone-request-threads 0` (one session, owning its weights)", &["--lone-request-threads", "0"]),
];

pub fn memory(effloc: &Path, o: &Options) -> String {
    let mut md = format!(
        "## What a scene costs, per export and session layout\n\nMachine: {}. Per added scene: RSS with 8 \
         copies of the file (other scene names) minus RSS with 1, over 7, once every scene has answered; \
         latency and throughput on one scene, wrk POSTing the 1280x960 q90 frame, medians of {} rounds \
         of {} s (the layouts interleaved, alternating their order).\n\n\
         | export | file | flags | per added scene | c=1 p50 | c=16 req/s |\n\
         |---|---:|---|---:|---:|---:|\n",
        machine(),
        o.rounds,
        o.seconds
    );
    for (name, model, both_layouts) in MODELS {
        let layouts = if both_layouts { &LAYOUTS[..] } else { &LAYOUTS[..1] };
        let Ok(meta) = std::fs::metadata(model) else {
            md += &format!("| {name} | (no `{model}`) | | | | |\n");
            continue;
        };
        let file_mib = meta.len() as f64 / 1048576.0;
        let (one, eight) = (scene_repository_of(model, 1), scene_repository_of(model, 8));
        let mut per_scene = Vec::new();
        for (layout, flags) in layouts {
            let (_, _, rss_one) = start_and_touch(effloc, &one, 1, flags);
            let (_, _, rss_eight) = start_and_touch(effloc, &eight, 8, flags);
            let per = (rss_eight - rss_one) / 7.0;
            eprintln!("[bench] memory: {name}, {layout}: {per:.0} MiB per added scene");
            per_scene.push(per);
        }
        let mut runs: Vec<(Vec<f64>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); layouts.len()];
        for round in 0..o.rounds {
            let mut order: Vec<usize> = (0..layouts.len()).collect();
            if round % 2 == 1 {
                order.reverse();
            }
            for i in order {
                let server = start_repository(effloc, &one, layouts[i].1);
                wait_for(&server.addr, "/readyz", "effloc --models");
                let path = ["/v1/scenes/s0/relocalize"];
                wrk_paths(&server.addr, 1, 1, &path); // warm-up
                let alone = wrk_paths(&server.addr, 1, o.seconds, &path);
                let loaded = wrk_paths(&server.addr, 16, o.seconds, &path);
                assert_eq!(alone.errors + loaded.errors, 0, "errors serving {model}");
                eprintln!(
                    "[bench] memory: round {round} {name}, {}: c=1 p50 {:.1} ms, c=16 {:.1} req/s",
                    layouts[i].0, alone.p50_ms, loaded.rps
                );
                runs[i].0.push(alone.p50_ms);
                runs[i].1.push(loaded.rps);
            }
        }
        for (i, (layout, _)) in layouts.iter().enumerate() {
            md += &format!(
                "| {name} | {file_mib:.0} MiB | {layout} | **{:.0} MiB** | {:.1} ms | {:.1} |\n",
                per_scene[i],
                median(runs[i].0.clone()),
                median(runs[i].1.clone())
            );
        }
    }
    md
}
