//! What geometric refinement costs a served pose.

use std::path::Path;

use crate::common::*;
use crate::Options;

/// A held-out frame of the shipped room (640 x 480 PNG, rendered by `scripts/setup.sh
/// --test`): refinement matches it against the map, as a robot's frame would be.
const ROOM_FRAME: &str = ".cache/test-room/seq-05/frame-000004.color.png";

/// The default model with its map, served with refinement on (one and two
/// refinement threads, and a lone request's matching kept on its own thread) and off
/// (`--refine`), interleaved, c=1 and c=16, POSTing a frame of the room; and, for the
/// regressed path, the same model with its map stripped; for the views' cost, the map
/// without its frames' views; with `baseline`, that build refining and not. Returns
/// markdown.
pub fn refinement(effloc: &Path, baseline: Option<&Path>, o: &Options) -> String {
    const MAPPED: &str = "models/effloc.onnx";
    const STRIPPED: &str = "target/bench/synthetic-room-no-map.onnx";
    const VIEWLESS: &str = "target/bench/synthetic-room-map-without-views.onnx";
    assert!(Path::new(ROOM_FRAME).is_file(), "{ROOM_FRAME}: run scripts/setup.sh --test first");
    let bytes = std::fs::read(MAPPED).expect("the default model");
    let (stripped, map) = effloc::onnx_metadata::split_off(&bytes, "effloc.map").expect("ONNX");
    assert!(!map.is_empty(), "{MAPPED} carries no map (scripts/setup.sh attaches the shipped one)");
    std::fs::create_dir_all("target/bench").expect("target/bench");
    std::fs::write(STRIPPED, &stripped).expect("write the stripped model");
    // The same map, its frames' views dropped: what the view check costs.
    let viewless = map.iter().fold(stripped, |model, (key, value)| {
        let value = if key == "effloc.map" {
            let mut m = effloc::geometry::SceneMap::from_metadata(value).expect("the shipped map reads");
            m.frames.iter_mut().for_each(|f| f.view = None);
            m.to_metadata()
        } else {
            value.clone()
        };
        effloc::onnx_metadata::with_entry(&model, key, &value).expect("ONNX")
    });
    std::fs::write(VIEWLESS, viewless).expect("write the model whose map has no views");
    let mut configs: Vec<(&str, &Path, &str, &[&str])> = vec![
        ("with its map, refined (--refine on)", effloc, MAPPED, &["--refine", "on"]),
        ("refined on two threads (--refine-workers 2)", effloc, MAPPED, &["--refine", "on", "--refine-workers", "2"]),
        ("with its map, --refine off", effloc, MAPPED, &["--refine", "off"]),
        ("map stripped (the regressed path alone)", effloc, STRIPPED, &[]),
        (
            "refined, matching on its own thread (--refine-alone-threads 1)",
            effloc,
            MAPPED,
            &["--refine", "on", "--refine-alone-threads", "1"],
        ),
        ("refined, the map without its views (no view check)", effloc, VIEWLESS, &["--refine", "on"]),
    ];
    if let Some(baseline) = baseline {
        configs.push(("the baseline build, refined (--refine on)", baseline, MAPPED, &["--refine", "on"]));
        configs.push(("the baseline build, --refine off", baseline, MAPPED, &["--refine", "off"]));
    }
    // The rows the summary compares, by where they stand in `configs`.
    const REFINED: usize = 0;
    const REFINE_OFF: usize = 2;
    const STRIPPED_MAP: usize = 3;
    const ONE_MATCHING_THREAD: usize = 4;
    const WITHOUT_VIEWS: usize = 5;
    const BASELINE_REFINED: usize = 6;
    const BASELINE_REFINE_OFF: usize = 7;
    let n = configs.len();
    let (mut c1, mut c16) = (vec![Vec::new(); n], vec![Vec::new(); n]);
    for round in 0..o.rounds {
        // Rotate who goes first: the machine's noise drifts.
        for k in 0..n {
            let i = (k + round) % n;
            let (name, binary, model, flags) = configs[i];
            let server = start_effloc_on(binary, model, flags);
            wait_for(&server.addr, "/readyz", name);
            wrk_body(&server.addr, 4, 2, &["/v1/relocalize"], ROOM_FRAME);
            c1[i].push(wrk_body(&server.addr, 1, o.seconds, &["/v1/relocalize"], ROOM_FRAME));
            c16[i].push(wrk_body(&server.addr, 16, o.seconds, &["/v1/relocalize"], ROOM_FRAME));
            eprintln!(
                "[bench] round {round} {name:<42} c=1 p50 {:6.1} ms, c=16 {:6.1} req/s",
                c1[i].last().unwrap().p50_ms,
                c16[i].last().unwrap().rps
            );
        }
    }
    let c1: Vec<Run> = c1.iter().map(|r| summarize(r)).collect();
    let c16: Vec<Run> = c16.iter().map(|r| summarize(r)).collect();
    let mut md = format!(
        "### What refinement costs\n\nMachine: {}. `scripts/bench.sh --refinement-only`: the default model \
         (with its map), wrk POSTing a held-out 640x480 PNG frame of the room (`{ROOM_FRAME}`), medians of {} \
         rounds of {} s, configurations interleaved:\n\n\
         | server | c=1 p50 / p90 ms | c=1 req/s | c=16 req/s | vs --refine off | c=16 p50 / p99 ms | errors |\n\
         |---|---:|---:|---:|---:|---:|---:|\n",
        machine(),
        o.rounds,
        o.seconds
    );
    for (i, (name, ..)) in configs.iter().enumerate() {
        md.push_str(&format!(
            "| {name} | {:.1} / {:.1} | {:.1} | {:.1} | {:.3} x | {:.1} / {:.1} | {} |\n",
            c1[i].p50_ms,
            c1[i].p90_ms,
            c1[i].rps,
            c16[i].rps,
            c16[i].rps / c16[REFINE_OFF].rps,
            c16[i].p50_ms,
            c16[i].p99_ms,
            c1[i].errors + c16[i].errors
        ));
    }
    md.push_str(&format!(
        "\nRefinement adds {:.1} ms at c=1 (p50, against --refine off); the regressed path with the map loaded \
         runs at {:.3} x the map-stripped model's c=16 throughput.\n",
        c1[REFINED].p50_ms - c1[REFINE_OFF].p50_ms,
        c16[REFINE_OFF].rps / c16[STRIPPED_MAP].rps
    ));
    md.push_str(&format!(
        "A lone request's matching spread over the idle cores: c=1 p50 {:.1} ms against {:.1} ms on its own \
         thread ({:.3} x; refinement adds {:.1} against {:.1} ms), c=16 {:.1} against {:.1} req/s.\n",
        c1[REFINED].p50_ms,
        c1[ONE_MATCHING_THREAD].p50_ms,
        c1[REFINED].p50_ms / c1[ONE_MATCHING_THREAD].p50_ms,
        c1[REFINED].p50_ms - c1[REFINE_OFF].p50_ms,
        c1[ONE_MATCHING_THREAD].p50_ms - c1[REFINE_OFF].p50_ms,
        c16[REFINED].rps,
        c16[ONE_MATCHING_THREAD].rps
    ));
    md.push_str(&format!(
        "The map's views (the check of a pose on one flat picture): c=1 p50 {:.1} ms against {:.1} ms without \
         them ({:.3} x), c=16 {:.1} against {:.1} req/s ({:.3} x).\n",
        c1[REFINED].p50_ms,
        c1[WITHOUT_VIEWS].p50_ms,
        c1[REFINED].p50_ms / c1[WITHOUT_VIEWS].p50_ms,
        c16[REFINED].rps,
        c16[WITHOUT_VIEWS].rps,
        c16[REFINED].rps / c16[WITHOUT_VIEWS].rps
    ));
    if baseline.is_some() {
        md.push_str(&format!(
            "Against the baseline build, refined: c=1 p50 {:.1} ms against {:.1} ms ({:.3} x), c=16 {:.1} against {:.1} req/s ({:.3} x).\n",
            c1[REFINED].p50_ms,
            c1[BASELINE_REFINED].p50_ms,
            c1[REFINED].p50_ms / c1[BASELINE_REFINED].p50_ms,
            c16[REFINED].rps,
            c16[BASELINE_REFINED].rps,
            c16[REFINED].rps / c16[BASELINE_REFINED].rps
        ));
        md.push_str(&format!(
            "The regressed path (--refine off) against the baseline build's: c=1 p50 {:.1} ms against {:.1} ms, c=16 {:.1} against {:.1} req/s ({:.3} x).\n",
            c1[REFINE_OFF].p50_ms,
            c1[BASELINE_REFINE_OFF].p50_ms,
            c16[REFINE_OFF].rps,
            c16[BASELINE_REFINE_OFF].rps,
            c16[REFINE_OFF].rps / c16[BASELINE_REFINE_OFF].rps
        ));
    }
    md
}
