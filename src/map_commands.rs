//! `effloc map build`, `effloc map attach` and `effloc map evaluate`: the command-line edge of
//! [`crate::geometry`] (errors as `anyhow`, progress on stderr, reports on stdout).

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use futures::StreamExt;

use crate::cli::{MapAttachArgs, MapBuildArgs, MapEvaluateArgs};
use crate::geometry::build::{self, View};
use crate::geometry::features::FeatureParams;
use crate::geometry::map::METADATA_KEY;
use crate::geometry::refine::{Outcome, Refinement};
use crate::geometry::{rotation, sevenscenes, Intrinsics, SceneMap};
use crate::metrics::{Metrics, Protocol};
use crate::refinement::{RefineMode, RefineRequest};
use crate::server;
use crate::service::{Relocalizer, Upload};

/// The camera of `--intrinsics` (a file, or fx,fy,cx,cy for `width` x `height`), or DATA/intrinsics.txt.
fn intrinsics(arg: Option<&str>, data: &Path, width: u32, height: u32) -> anyhow::Result<Intrinsics> {
    match arg {
        Some(text) if text.contains(',') => Ok(Intrinsics::parse_for(text, width, height)?),
        Some(file) => {
            let text = std::fs::read_to_string(file).with_context(|| format!("cannot read {file}"))?;
            Intrinsics::parse_file(&text).with_context(|| file.to_string())
        }
        None => {
            let file = data.join("intrinsics.txt");
            let text = std::fs::read_to_string(&file).with_context(|| {
                format!("cannot read {}: 7-Scenes-style folders record no camera; pass --intrinsics", file.display())
            })?;
            Intrinsics::parse_file(&text).with_context(|| file.display().to_string())
        }
    }
}

pub fn build(args: MapBuildArgs) -> anyhow::Result<()> {
    if args.every == 0 {
        bail!("--every must be at least 1");
    }
    let started = Instant::now();
    let views = sevenscenes::read_split(&args.data, &args.split)?;
    let Some(first) = views.first() else {
        bail!("{}: the {} split lists no frames", args.data.display(), args.split);
    };
    let first = build::read_grey(&first.colour)?;
    let k = intrinsics(args.intrinsics.as_deref(), &args.data, first.width, first.height)?;
    let params = FeatureParams { max_keypoints: args.max_keypoints, ..FeatureParams::default() };
    let chosen: Vec<&View> = views.iter().step_by(args.every).collect();
    let scene = match args.scene {
        Some(s) => s,
        None => args.data.file_name().and_then(|n| n.to_str()).unwrap_or("scene").to_string(),
    };
    let mut frames = Vec::with_capacity(chosen.len());
    for (i, view) in chosen.iter().enumerate() {
        frames.push(build::map_view(view, &k, &params)?);
        if (i + 1) % 100 == 0 || i + 1 == chosen.len() {
            eprintln!("[map] {}/{} frames, {:.1} s", i + 1, chosen.len(), started.elapsed().as_secs_f64());
        }
    }
    let map = SceneMap { scene, intrinsics: k, features: params, frames };
    let bytes = map.to_bytes();
    std::fs::write(&args.out, &bytes).with_context(|| format!("cannot write {}", args.out.display()))?;
    let report = serde_json::json!({
        "map": args.out,
        "scene": map.scene,
        "frames": map.frames.len(),
        "points": map.points(),
        "bytes": bytes.len(),
        "memory_bytes": map.memory_bytes(),
        "seconds": (started.elapsed().as_secs_f64() * 10.0).round() / 10.0,
        "intrinsics": map.intrinsics,
        "features": map.features,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// One evaluated frame.
struct Row {
    name: String,
    truth: ([f64; 3], [f64; 4]),
    regressed: ([f64; 3], [f64; 4]),
    refinement: Refinement,
    /// The network's confidence: similarity to the nearest training frame, in_scene.
    similarity: f64,
    in_scene: bool,
}

impl Row {
    fn answered(&self) -> ([f64; 3], [f64; 4]) {
        match self.refinement.outcome {
            Outcome::Refined { position, orientation } => (position, orientation),
            Outcome::Regressed(_) => self.regressed,
        }
    }

    fn refined(&self) -> bool {
        matches!(self.refinement.outcome, Outcome::Refined { .. })
    }
}

fn errors(truth: ([f64; 3], [f64; 4]), pose: ([f64; 3], [f64; 4])) -> (f64, f64) {
    let d = (0..3).map(|a| (truth.0[a] - pose.0[a]).powi(2)).sum::<f64>().sqrt();
    (d, rotation::angle_deg(truth.1, pose.1))
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2.0,
    }
}

fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    v[((p / 100.0) * (v.len() - 1) as f64).round() as usize]
}

pub fn attach(args: MapAttachArgs) -> anyhow::Result<()> {
    let model = std::fs::read(&args.model).with_context(|| format!("cannot read {}", args.model.display()))?;
    let map = SceneMap::read(&args.map).with_context(|| args.map.display().to_string())?;
    let scene = crate::onnx_metadata::metadata_value(&model, "effloc.scene")
        .with_context(|| args.model.display().to_string())?
        .unwrap_or_default();
    if scene != map.scene {
        bail!(
            "{} is of scene `{scene}` but {} maps `{}`: rebuild the map with --scene {scene}",
            args.model.display(),
            args.map.display(),
            map.scene
        );
    }
    let out = crate::onnx_metadata::with_entry(&model, METADATA_KEY, &map.to_metadata())
        .with_context(|| args.model.display().to_string())?;
    // Written aside, then renamed: a model repository polling the folder never reads half a file.
    let partial = args.out.with_extension("onnx.partial");
    std::fs::write(&partial, &out).with_context(|| format!("cannot write {}", partial.display()))?;
    std::fs::rename(&partial, &args.out).with_context(|| format!("cannot write {}", args.out.display()))?;
    eprintln!(
        "wrote {} ({:.1} MB: the model's {:.1} MB and its map's {} frames, {} points)",
        args.out.display(),
        out.len() as f64 / 1e6,
        (out.len() - map.to_metadata().len()) as f64 / 1e6,
        map.frames.len(),
        map.points()
    );
    Ok(())
}

pub async fn evaluate(args: MapEvaluateArgs) -> anyhow::Result<()> {
    let mut views = sevenscenes::read_split(&args.data, &args.split)?;
    if let Some(n) = args.limit {
        views.truncate(n);
    }
    let metrics = Arc::new(Metrics::new());
    let engine = args.engine.clone();
    let repository = tokio::task::spawn_blocking(move || {
        let repository = server::open_repository(&engine, 1, metrics.clone())?;
        repository.skip_settles_after_start_up();
        repository.warm_up();
        anyhow::Ok((repository, metrics))
    })
    .await??;
    let (repository, metrics) = repository;
    let service = Arc::new(Relocalizer::start(repository, server::service_config(&args.engine), metrics));
    // Every frame through the service's own pipeline, a queue's worth at a time: they
    // batch as a server's requests would, and refine on its refinement workers.
    let in_flight = args.engine.queue_capacity.clamp(1, 32);
    let request = RefineRequest { mode: RefineMode::On, ..RefineRequest::default() };
    let mut done = 0usize;
    let total = views.len();
    let answers: Vec<_> = futures::stream::iter(views.iter().map(|view| {
        let (service, path) = (service.clone(), view.colour.clone());
        async move {
            let bytes = tokio::fs::read(&path).await.with_context(|| format!("cannot read {}", path.display()))?;
            service
                .relocalize(Protocol::Local, None, Upload::unbudgeted(bytes.into()), request)
                .await
                .with_context(|| path.display().to_string())
        }
    }))
    .buffered(in_flight)
    .inspect(|_| {
        done += 1;
        if done % 50 == 0 || done == total {
            eprintln!("[map evaluate] {done}/{total} frames");
        }
    })
    .collect::<Vec<anyhow::Result<_>>>()
    .await
    .into_iter()
    .collect::<anyhow::Result<_>>()?;
    tokio::task::spawn_blocking({
        let service = service.clone();
        move || service.shutdown()
    })
    .await?;
    let mut rows = Vec::with_capacity(views.len());
    for (view, answer) in views.iter().zip(answers) {
        let Some(refinement) = answer.refinement.clone() else {
            bail!("{}: the model carries no map (attach one: effloc map attach)", args.engine.model.display());
        };
        let network = answer.regressed.unwrap_or(answer.pose);
        let o = network.orientation;
        rows.push(Row {
            name: view.name.clone(),
            truth: (view.position, view.orientation),
            regressed: (network.position, [o.w, o.x, o.y, o.z]),
            refinement,
            similarity: answer.confidence.as_ref().map_or(f64::NAN, |c| c.nearest.similarity),
            in_scene: answer.confidence.as_ref().is_none_or(|c| c.in_scene),
        });
    }
    if let Some(path) = &args.csv {
        write_csv(path, &rows)?;
    }
    let summary = summarise(&rows, args.out_of_scene);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_markdown(&summary, &args);
    }
    Ok(())
}

fn summarise(rows: &[Row], out_of_scene: bool) -> serde_json::Value {
    let n = rows.len().max(1) as f64;
    let refined = rows.iter().filter(|r| r.refined()).count();
    let mut reasons = std::collections::BTreeMap::<String, usize>::new();
    for r in rows {
        if let Outcome::Regressed(why) = &r.refinement.outcome {
            *reasons.entry(why.label().to_string()).or_default() += 1;
        }
    }
    let times: Vec<f64> = rows.iter().map(|r| r.refinement.elapsed_ms).collect();
    let mut summary = serde_json::json!({
        "frames": rows.len(),
        "refined": refined,
        "refined_share": refined as f64 / n,
        "kept_regressed": reasons,
        "refine_ms_p50": median(times.clone()),
        "refine_ms_p90": percentile(times, 90.0),
        "features_ms_p50": median(rows.iter().map(|r| r.refinement.elapsed_ms - r.refinement.matching_ms - r.refinement.pnp_ms).collect()),
        "matching_ms_p50": median(rows.iter().map(|r| r.refinement.matching_ms).collect()),
        "pnp_ms_p50": median(rows.iter().map(|r| r.refinement.pnp_ms).collect()),
    });
    if out_of_scene {
        return summary;
    }
    let stats = |pick: &dyn Fn(&Row) -> ([f64; 3], [f64; 4])| {
        let (t, r): (Vec<f64>, Vec<f64>) = rows.iter().map(|row| errors(row.truth, pick(row))).unzip();
        let within = |m: f64, d: f64| t.iter().zip(&r).filter(|(a, b)| **a <= m && **b <= d).count() as f64 / n;
        serde_json::json!({
            "median_m": median(t.clone()), "median_deg": median(r.clone()),
            "mean_m": t.iter().sum::<f64>() / n, "mean_deg": r.iter().sum::<f64>() / n,
            "p90_m": percentile(t.clone(), 90.0),
            "within_5cm_5deg": within(0.05, 5.0), "within_2cm_2deg": within(0.02, 2.0),
        })
    };
    summary["regressed"] = stats(&|r: &Row| r.regressed);
    summary["answered"] = stats(&|r: &Row| r.answered());
    let refined_rows: Vec<&Row> = rows.iter().filter(|r| r.refined()).collect();
    let (t, d): (Vec<f64>, Vec<f64>) = refined_rows.iter().map(|r| errors(r.truth, r.answered())).unzip();
    summary["refined_only"] = serde_json::json!({
        "median_m": median(t.clone()), "median_deg": median(d),
        "wrong_over_50cm": t.iter().filter(|v| **v > 0.5).count(),
    });
    summary
}

fn print_markdown(s: &serde_json::Value, args: &MapEvaluateArgs) {
    println!("# {} ({} split, {} frames)\n", args.data.display(), args.split, s["frames"]);
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    println!(
        "refined {} of {} ({:.1} %); kept regressed: {}; refinement {:.1} ms p50, {:.1} ms p90 \
         (p50 of its parts: decoding and features {:.1}, matching {:.1}, PnP {:.1} ms)\n",
        s["refined"],
        s["frames"],
        100.0 * f(&s["refined_share"]),
        s["kept_regressed"],
        f(&s["refine_ms_p50"]),
        f(&s["refine_ms_p90"]),
        f(&s["features_ms_p50"]),
        f(&s["matching_ms_p50"]),
        f(&s["pnp_ms_p50"])
    );
    if args.out_of_scene {
        return;
    }
    println!("| poses | median | mean | p90 position | within 5 cm / 5 deg | within 2 cm / 2 deg |");
    println!("| --- | --- | --- | --- | --- | --- |");
    for (label, key) in [("regressed (the network)", "regressed"), ("answered (refined where accepted)", "answered")] {
        let r = &s[key];
        println!(
            "| {label} | {:.3} m, {:.2} deg | {:.3} m, {:.2} deg | {:.3} m | {:.1} % | {:.1} % |",
            f(&r["median_m"]),
            f(&r["median_deg"]),
            f(&r["mean_m"]),
            f(&r["mean_deg"]),
            f(&r["p90_m"]),
            100.0 * f(&r["within_5cm_5deg"]),
            100.0 * f(&r["within_2cm_2deg"])
        );
    }
    let r = &s["refined_only"];
    println!(
        "\nrefined frames alone: median {:.4} m, {:.3} deg; {} of them more than 0.5 m off",
        f(&r["median_m"]),
        f(&r["median_deg"]),
        r["wrong_over_50cm"]
    );
}

fn write_csv(path: &Path, rows: &[Row]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut out = String::from(
        "name,tx,ty,tz,qw,qx,qy,qz,reg_tx,reg_ty,reg_tz,reg_qw,reg_qx,reg_qy,reg_qz,pose_source,reason,\
         ans_tx,ans_ty,ans_tz,ans_qw,ans_qx,ans_qy,ans_qz,matches,inliers,reprojection_px,refine_ms,err_m,err_deg,\
         reg_err_m,reg_err_deg,cand_err_m,cand_err_deg,similarity,in_scene\n",
    );
    for r in rows {
        let a = r.answered();
        let (source, reason) = match &r.refinement.outcome {
            Outcome::Refined { .. } => ("refined", String::new()),
            Outcome::Regressed(why) => ("regressed", why.label().to_string()),
        };
        let (em, ed) = errors(r.truth, a);
        let (rm, rd) = errors(r.truth, r.regressed);
        let nums =
            |p: ([f64; 3], [f64; 4])| p.0.iter().chain(&p.1).map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(",");
        let (cm, cd) = r.refinement.candidate.map_or((f64::NAN, f64::NAN), |c| errors(r.truth, c));
        writeln!(
            out,
            "{},{},{},{source},{reason},{},{},{},{:.3},{:.2},{em:.5},{ed:.4},{rm:.4},{rd:.3},{cm:.4},{cd:.3},{:.4},{}",
            r.name,
            nums(r.truth),
            nums(r.regressed),
            nums(a),
            r.refinement.matches,
            r.refinement.inliers,
            r.refinement.reprojection_error_px.unwrap_or(f64::NAN),
            r.refinement.elapsed_ms,
            r.similarity,
            r.in_scene
        )?;
    }
    std::fs::write(path, out).with_context(|| format!("cannot write {}", path.display()))
}
