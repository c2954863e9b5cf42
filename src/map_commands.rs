//! `effloc map build`, `effloc map attach` and `effloc map evaluate`: the command-line edge of
//! [`crate::geometry`] (errors as `anyhow`, progress on stderr, reports on stdout).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context};
use futures::StreamExt;

use crate::cli::{EngineArgs, MapAttachArgs, MapBuildArgs, MapCalibrateArgs, MapEvaluateArgs, MapGeometry};
use crate::confidence::geometric::{self, GeometricCalibration, Sample};
use crate::confidence::score::median;
use crate::confidence::{Confidence, SceneIndex};
use crate::geometry::build::{self, RecordedSplit, View};
use crate::geometry::features::FeatureParams;
use crate::geometry::map::METADATA_KEY;
use crate::geometry::refine::{distance, Outcome, Refinement};
use crate::geometry::triangulate::{self, PosedFeatures, TriangulationParams};
use crate::geometry::view::ViewGrid;
use crate::geometry::{cambridge, reconstruction, rotation, sevenscenes, Intrinsics, SceneMap};
use crate::metrics::{Metrics, Protocol};
use crate::refinement::{RefineMode, RefineRequest};
use crate::server;
use crate::service::{Relocalization, Relocalizer, Upload};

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

/// The split as the folder's layout records it: a COLMAP text model where the folder
/// has one, Cambridge Landmarks' where it has dataset_train.txt, else 7-Scenes'.
/// `camera_given` (--intrinsics): a Cambridge model is not read, since the camera given
/// replaces the one it would refuse (distortion, focal lengths apart), and its points
/// were measured through that camera. `with_points`: the reconstruction's points, which
/// only the build checks.
fn read_recorded(data: &Path, split: &str, camera_given: bool, with_points: bool) -> anyhow::Result<RecordedSplit> {
    if crate::geometry::colmap::model_folder(data).is_some() {
        return Ok(crate::geometry::colmap::read_split(data, split, with_points)?);
    }
    if cambridge::is_layout(data) {
        if camera_given {
            return Ok(RecordedSplit { views: cambridge::read_split_views(data, split)?, ..RecordedSplit::default() });
        }
        return Ok(cambridge::read_split(data, split)?);
    }
    Ok(RecordedSplit { views: sevenscenes::read_split(data, split)?, ..RecordedSplit::default() })
}

/// The split's frames (without reading a Cambridge model, which need not hold the
/// held-out frames' cameras).
fn read_views(data: &Path, split: &str) -> anyhow::Result<Vec<View>> {
    Ok(read_recorded(data, split, true, false)?.views)
}

/// `effloc map build`: reads the scene's training frames, extracts their features and
/// lifts them to 3D (depth or triangulation), and writes the map.
pub fn build(args: MapBuildArgs) -> anyhow::Result<()> {
    if args.every == 0 {
        bail!("--every must be at least 1");
    }
    let started = Instant::now();
    let RecordedSplit { views, camera, reconstruction } =
        read_recorded(&args.data, &args.split, args.intrinsics.is_some(), true)?;
    let Some(first) = views.first() else {
        bail!("{}: the {} split lists no frames", args.data.display(), args.split);
    };
    let first = build::read_grey(&first.colour)?;
    let k = match (camera, args.intrinsics.as_deref()) {
        (Some(k), None) => k,
        (_, given) => intrinsics(given, &args.data, first.width, first.height)?,
    };
    // Before hours of features: the layout's own points must agree with its poses and
    // the camera (a convention read wrong shows here, naming the file).
    let checked = match &reconstruction {
        Some(r) => {
            let report = reconstruction::check(r, &views, &k, reconstruction::MAX_MEDIAN_REPROJECTION_PX)?;
            eprintln!(
                "[map] {}: {} observations of {} points in {} frames reproject {:.2} px (median), {:.2} px (90th)",
                report.source.display(),
                report.observations,
                report.points,
                report.views_checked,
                report.median_px,
                report.p90_px
            );
            Some(report)
        }
        None => None,
    };
    let params = FeatureParams { max_keypoints: args.max_keypoints, ..FeatureParams::default() };
    let chosen: Vec<&View> = views.iter().step_by(args.every).collect();
    let scene = match args.scene {
        Some(s) => s,
        None => args.data.file_name().and_then(|n| n.to_str()).unwrap_or("scene").to_string(),
    };
    let mut frames = Vec::with_capacity(chosen.len());
    let mut posed = Vec::new();
    for (i, view) in chosen.iter().enumerate() {
        match args.geometry {
            MapGeometry::Depth => {
                let grid = (args.view_every > 0 && i % args.view_every == 0).then_some(ViewGrid::DEFAULT);
                frames.push(build::map_view(view, &k, &params, grid)?)
            }
            MapGeometry::Triangulate => {
                let grey = build::read_grey(&view.colour)?;
                build::check_camera(&view.colour, &grey, &k)?;
                let features = crate::geometry::features::extract(&grey, &params)?;
                posed.push(PosedFeatures {
                    name: view.name.clone(),
                    position: view.position,
                    orientation: view.orientation,
                    features,
                });
            }
        }
        if (i + 1) % 100 == 0 || i + 1 == chosen.len() {
            eprintln!("[map] {}/{} frames, {:.1} s", i + 1, chosen.len(), started.elapsed().as_secs_f64());
        }
    }
    if args.geometry == MapGeometry::Triangulate {
        eprintln!("[map] triangulating matches between neighbouring frames from their known poses");
        let params = TriangulationParams {
            neighbours: args.neighbours,
            min_baseline_m: args.min_baseline_m,
            min_ray_angle_deg: args.min_ray_angle_deg,
            ..TriangulationParams::default()
        };
        frames = triangulate::triangulate(&posed, &k, &params);
    }
    let map = SceneMap { scene, intrinsics: k, features: params, frames };
    let bytes = map.to_bytes();
    std::fs::write(&args.out, &bytes).with_context(|| format!("cannot write {}", args.out.display()))?;
    let report = serde_json::json!({
        "map": args.out,
        "scene": map.scene,
        "frames": map.frames.len(),
        "points": map.points(),
        "views": map.frames.iter().filter(|f| f.view.is_some()).count(),
        "bytes": bytes.len(),
        "memory_bytes": map.memory_bytes(),
        "seconds": (started.elapsed().as_secs_f64() * 10.0).round() / 10.0,
        "intrinsics": map.intrinsics,
        "features": map.features,
        "geometry": format!("{:?}", args.geometry).to_lowercase(),
        "reconstruction_check": checked,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    Ok(())
}

/// Which of a row's poses a summary reads (the regressed, the answered, ...).
type PoseOf = dyn Fn(&Row) -> ([f64; 3], [f64; 4]);

/// One evaluated frame.
struct Row {
    name: String,
    truth: ([f64; 3], [f64; 4]),
    answer: Answered,
    /// Distance from the true position to the nearest training frame's.
    nearest_train_m: f64,
}

/// What the service answered for one image, as evaluation reads it.
struct Answered {
    /// The network's pose.
    regressed: ([f64; 3], [f64; 4]),
    refinement: Refinement,
    /// The answer's confidence (the geometry's where the pose was refined and the map
    /// is calibrated), when the model has a scene index.
    confidence: Option<Confidence>,
}

impl Answered {
    fn pose(&self) -> ([f64; 3], [f64; 4]) {
        match self.refinement.outcome {
            Outcome::Refined { position, orientation } => (position, orientation),
            Outcome::Regressed(_) => self.regressed,
        }
    }

    fn refined(&self) -> bool {
        matches!(self.refinement.outcome, Outcome::Refined { .. })
    }

    fn score(&self) -> f64 {
        self.confidence.as_ref().map_or(f64::NAN, |c| c.score)
    }
}

impl Row {
    /// An image with no ground truth (an image of elsewhere): its truth and distances are NaN.
    fn unknown(name: String, answer: Answered) -> Self {
        let truth = ([f64::NAN; 3], [f64::NAN; 4]);
        Self { name, truth, answer, nearest_train_m: f64::NAN }
    }

    fn answered(&self) -> ([f64; 3], [f64; 4]) {
        self.answer.pose()
    }

    fn refined(&self) -> bool {
        self.answer.refined()
    }
}

fn errors(truth: ([f64; 3], [f64; 4]), pose: ([f64; 3], [f64; 4])) -> (f64, f64) {
    (distance(truth.0, pose.0), rotation::angle_deg(truth.1, pose.1))
}

/// `effloc map attach`: writes the model with the map (and its calibration) inside.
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
    let calibration = match &args.confidence {
        Some(file) => {
            let text = std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
            Some(GeometricCalibration::from_json(&text).with_context(|| file.display().to_string())?.to_json())
        }
        None => None,
    };
    let encoded = map.to_metadata();
    let mut entries = vec![(METADATA_KEY, encoded.as_str())];
    entries.extend(calibration.as_deref().map(|c| (geometric::METADATA_KEY, c)));
    // Any map the model had goes, and with it what was calibrated with that map.
    let out = crate::onnx_metadata::replace_prefixed(&model, METADATA_KEY, &entries)
        .with_context(|| args.model.display().to_string())?;
    write_model(&args.out, &out)?;
    eprintln!(
        "wrote {} ({:.1} MB: the model's {:.1} MB and its map's {} frames, {} points){}",
        args.out.display(),
        out.len() as f64 / 1e6,
        (out.len() - encoded.len()) as f64 / 1e6,
        map.frames.len(),
        map.points(),
        if calibration.is_some() {
            ", with the refined poses' confidence"
        } else {
            "; refined poses answer the network's confidence until `effloc map calibrate` runs"
        }
    );
    Ok(())
}

/// Written aside, then renamed: a model repository polling the folder never reads half a file.
fn write_model(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    let partial = path.with_extension("onnx.partial");
    std::fs::write(&partial, bytes).with_context(|| format!("cannot write {}", partial.display()))?;
    std::fs::rename(&partial, path).with_context(|| format!("cannot write {}", path.display()))
}

/// The service's own pipeline, started once for every image an evaluation sends.
struct Evaluator {
    service: Arc<Relocalizer>,
    model: PathBuf,
    in_flight: usize,
    request: RefineRequest,
}

impl Evaluator {
    async fn start(engine: &EngineArgs, request: RefineRequest) -> anyhow::Result<Evaluator> {
        let metrics = Arc::new(Metrics::new());
        let args = engine.clone();
        let (repository, metrics) = tokio::task::spawn_blocking(move || {
            let repository = server::open_repository(&args, 1, metrics.clone())?;
            repository.skip_settles_after_start_up();
            repository.warm_up();
            anyhow::Ok((repository, metrics))
        })
        .await??;
        let service = Arc::new(Relocalizer::start(repository, server::service_config(engine), metrics));
        Ok(Evaluator { service, model: engine.model.clone(), in_flight: engine.queue_capacity.clamp(1, 32), request })
    }

    /// The served scene's index, as loaded (its calibration sets the scores' scale).
    fn index(&self) -> Option<Arc<SceneIndex>> {
        self.service.repository().list().into_iter().find(|s| s.default).and_then(|s| s.index)
    }

    /// Every image through the pipeline, a queue's worth at a time: they batch as a
    /// server's requests would, and refine on its refinement workers.
    async fn relocalize_all(&self, images: &[PathBuf], label: &str) -> anyhow::Result<Vec<Answered>> {
        let (mut done, total) = (0usize, images.len());
        let request = self.request;
        let answers: Vec<_> = futures::stream::iter(images.iter().map(|path| {
            let (service, path) = (self.service.clone(), path.clone());
            async move {
                let bytes = tokio::fs::read(&path).await.with_context(|| format!("cannot read {}", path.display()))?;
                service
                    .relocalize(Protocol::Local, None, Upload::unbudgeted(bytes.into()), request)
                    .await
                    .with_context(|| path.display().to_string())
            }
        }))
        .buffered(self.in_flight)
        .inspect(|_| {
            done += 1;
            if done % 50 == 0 || done == total {
                eprintln!("[{label}] {done}/{total} images");
            }
        })
        .collect::<Vec<anyhow::Result<_>>>()
        .await
        .into_iter()
        .collect::<anyhow::Result<_>>()?;
        answers
            .into_iter()
            .map(|answer: Relocalization| {
                let Some(refinement) = answer.refinement.clone() else {
                    bail!("{}: the model carries no map (attach one: effloc map attach)", self.model.display());
                };
                let network = answer.regressed.unwrap_or(answer.pose);
                let o = network.orientation;
                Ok(Answered {
                    regressed: (network.position, [o.w, o.x, o.y, o.z]),
                    refinement,
                    confidence: answer.confidence.clone(),
                })
            })
            .collect()
    }

    /// Finishes every queued job and stops the workers.
    async fn finish(self) -> anyhow::Result<()> {
        let service = self.service;
        tokio::task::spawn_blocking(move || service.shutdown()).await?;
        Ok(())
    }
}

/// The split's frames through the service, with their ground truth.
async fn evaluate_split(
    evaluator: &Evaluator,
    data: &Path,
    split: &str,
    limit: Option<usize>,
) -> anyhow::Result<Vec<Row>> {
    let mut views = read_views(data, split)?;
    if let Some(n) = limit {
        views.truncate(n);
    }
    // Where the training frames stood: how far each held-out frame is from all of them.
    let trained: Vec<[f64; 3]> = match read_views(data, "train") {
        Ok(train) => train.iter().map(|v| v.position).collect(),
        Err(_) => Vec::new(),
    };
    let images: Vec<PathBuf> = views.iter().map(|v| v.colour.clone()).collect();
    let answers = evaluator.relocalize_all(&images, &format!("map evaluate {split}")).await?;
    Ok(views
        .into_iter()
        .zip(answers)
        .map(|(view, answer)| {
            let nearest_train_m = trained.iter().map(|p| distance(*p, view.position)).fold(f64::INFINITY, f64::min);
            Row { name: view.name, truth: (view.position, view.orientation), answer, nearest_train_m }
        })
        .collect())
}

/// The request every evaluated frame is sent with: refinement on, and `--intrinsics` if given.
fn evaluation_request(intrinsics: Option<&str>) -> anyhow::Result<RefineRequest> {
    let intrinsics = intrinsics.map(RefineRequest::parse_intrinsics).transpose().context("--intrinsics")?;
    Ok(RefineRequest { mode: RefineMode::On, intrinsics })
}

/// Images under `dir` (PNG or JPEG, depth maps skipped), sorted, at most `limit` spread over them.
fn images_under(dir: &Path, limit: usize) -> anyhow::Result<Vec<PathBuf>> {
    let mut found = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(folder) = pending.pop() {
        for entry in std::fs::read_dir(&folder).with_context(|| format!("cannot read {}", folder.display()))? {
            let path = entry?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_ascii_lowercase();
            if path.is_dir() {
                pending.push(path);
            } else if !name.ends_with(".depth.png") && [".png", ".jpg", ".jpeg"].iter().any(|ext| name.ends_with(ext)) {
                found.push(path);
            }
        }
    }
    found.sort();
    if found.is_empty() {
        bail!("{}: no PNG or JPEG images found", dir.display());
    }
    let step = found.len().div_ceil(limit.max(1));
    Ok(found.into_iter().step_by(step).collect())
}

/// `effloc map evaluate`: every frame of a split through the service's pipeline, and
/// Table I for the regressed and the refined poses.
pub async fn evaluate(args: MapEvaluateArgs) -> anyhow::Result<()> {
    let evaluator = Evaluator::start(&args.engine, evaluation_request(args.intrinsics.as_deref())?).await?;
    let rows = evaluate_split(&evaluator, &args.data, &args.split, args.limit).await?;
    let negatives = match &args.negatives {
        Some(dir) => {
            let images = images_under(dir, args.negatives_limit)?;
            let answers = evaluator.relocalize_all(&images, "map evaluate negatives").await?;
            let rows = images.into_iter().zip(answers).map(|(path, answer)| {
                // Named as under the folder, as the split's frames are under the dataset.
                let name = path.strip_prefix(dir).unwrap_or(&path).display().to_string();
                Row::unknown(name, answer)
            });
            Some(rows.collect::<Vec<_>>())
        }
        None => None,
    };
    evaluator.finish().await?;
    if let Some(path) = &args.csv {
        write_csv(path, &rows)?;
    }
    if let (Some(path), Some(negatives)) = (&args.negatives_csv, &negatives) {
        write_csv(path, negatives)?;
    }
    let mut summary = summarise(&rows, args.out_of_scene);
    if let Some(negatives) = &negatives {
        summary["negatives"] = summarise_negatives(&rows, negatives);
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_markdown(&summary, &args);
    }
    Ok(())
}

/// `effloc map calibrate`: fits the refined poses' confidence on held-out frames and
/// writes it into the model.
pub async fn calibrate(args: MapCalibrateArgs) -> anyhow::Result<()> {
    let started = Instant::now();
    let evaluator = Evaluator::start(&args.engine, evaluation_request(None)?).await?;
    let index = evaluator.index();
    let rows = evaluate_split(&evaluator, &args.data, &args.split, None).await?;
    evaluator.finish().await?;
    let samples: Vec<Sample> = rows
        .iter()
        .filter(|r| r.refined())
        .filter_map(|r| {
            let (error_m, error_deg) = errors(r.truth, r.answered());
            r.answer.refinement.uncertainty.map(|deviation| Sample { deviation, error_m, error_deg })
        })
        .collect();
    let source =
        format!("{} split of {} ({} frames, {} refined)", args.split, args.data.display(), rows.len(), samples.len());
    // On the network's scale, so refined and regressed scores rank on one axis.
    let scale = index.as_ref().map(|i| (i.calibration.typical_error_m, i.calibration.typical_error_deg));
    let calibration = GeometricCalibration::fit(&samples, scale, source)?;
    let (predicted, actual): (Vec<f64>, Vec<f64>) =
        samples.iter().map(|s| (calibration.expected_error(&s.deviation).position_m, s.error_m)).unzip();
    let out = args.out.clone().unwrap_or_else(|| args.engine.model.clone());
    let model =
        std::fs::read(&args.engine.model).with_context(|| format!("cannot read {}", args.engine.model.display()))?;
    let written = crate::onnx_metadata::with_entry(&model, geometric::METADATA_KEY, &calibration.to_json())
        .with_context(|| args.engine.model.display().to_string())?;
    write_model(&out, &written)?;
    if let Some(file) = &args.save {
        std::fs::write(file, calibration.to_json() + "\n")
            .with_context(|| format!("cannot write {}", file.display()))?;
    }
    let report = serde_json::json!({
        "model": out,
        "calibration": calibration,
        "spearman_expected_vs_error_m": spearman(&predicted, &actual),
        "seconds": (started.elapsed().as_secs_f64() * 10.0).round() / 10.0,
    });
    println!("{}", serde_json::to_string_pretty(&report)?);
    if index.is_none() {
        eprintln!("note: the model has no scene index, so its answers carry no confidence to replace (python -m effloc.index)");
    }
    Ok(())
}

fn summarise(rows: &[Row], out_of_scene: bool) -> serde_json::Value {
    let n = rows.len().max(1) as f64;
    let refined = rows.iter().filter(|r| r.refined()).count();
    let mut reasons = std::collections::BTreeMap::<String, usize>::new();
    for r in rows {
        if let Outcome::Regressed(why) = &r.answer.refinement.outcome {
            *reasons.entry(why.label().to_string()).or_default() += 1;
        }
    }
    let times: Vec<f64> = rows.iter().map(|r| r.answer.refinement.elapsed_ms).collect();
    let mut summary = serde_json::json!({
        "frames": rows.len(),
        "refined": refined,
        "refined_share": refined as f64 / n,
        "kept_regressed": reasons,
        "refine_ms_p50": median(times.clone()),
        "refine_ms_p90": percentile(&times, 90.0),
        "features_ms_p50": median(rows.iter().map(|r| {
            let f = &r.answer.refinement;
            f.elapsed_ms - f.matching_ms - f.pnp_ms
        }).collect()),
        "matching_ms_p50": median(rows.iter().map(|r| r.answer.refinement.matching_ms).collect()),
        "pnp_ms_p50": median(rows.iter().map(|r| r.answer.refinement.pnp_ms).collect()),
    });
    if out_of_scene {
        return summary;
    }
    let stats = |pick: &PoseOf| {
        let (t, r): (Vec<f64>, Vec<f64>) = rows.iter().map(|row| errors(row.truth, pick(row))).unzip();
        let within = |m: f64, d: f64| t.iter().zip(&r).filter(|(a, b)| **a <= m && **b <= d).count() as f64 / n;
        serde_json::json!({
            "median_m": median(t.clone()), "median_deg": median(r.clone()),
            "mean_m": t.iter().sum::<f64>() / n, "mean_deg": r.iter().sum::<f64>() / n,
            "p90_m": percentile(&t, 90.0),
            "within_5cm_5deg": within(0.05, 5.0), "within_2cm_2deg": within(0.02, 2.0),
        })
    };
    summary["regressed"] = stats(&|r: &Row| r.answer.regressed);
    summary["answered"] = stats(&|r: &Row| r.answered());
    let refined_rows: Vec<&Row> = rows.iter().filter(|r| r.refined()).collect();
    let (t, d): (Vec<f64>, Vec<f64>) = refined_rows.iter().map(|r| errors(r.truth, r.answered())).unzip();
    summary["refined_only"] = serde_json::json!({
        "median_m": median(t.clone()), "median_deg": median(d),
        "wrong_over_50cm": t.iter().filter(|v| **v > 0.5).count(),
    });
    summary["confidence"] = summarise_confidence(rows);
    summary["by_distance_to_training"] = summarise_by_distance(rows);
    summary
}

/// Refined share and answered error of the frames by how far they stand from every
/// training frame: what a client far from where the scene was recorded gets.
fn summarise_by_distance(rows: &[Row]) -> serde_json::Value {
    let bands = [(0.0, 0.1), (0.1, 0.25), (0.25, 0.5), (0.5, f64::INFINITY)];
    let out: Vec<serde_json::Value> = bands
        .iter()
        .filter_map(|&(low, high)| {
            let band: Vec<&Row> =
                rows.iter().filter(|r| r.nearest_train_m >= low && r.nearest_train_m < high).collect();
            if band.is_empty() {
                return None;
            }
            let refined = band.iter().filter(|r| r.refined()).count();
            let (t, d): (Vec<f64>, Vec<f64>) = band.iter().map(|r| errors(r.truth, r.answered())).unzip();
            let within = t.iter().zip(&d).filter(|(m, g)| **m <= 0.05 && **g <= 5.0).count();
            Some(serde_json::json!({
                "from_m": low, "to_m": if high.is_finite() { serde_json::json!(high) } else { serde_json::Value::Null },
                "frames": band.len(), "refined_share": refined as f64 / band.len() as f64,
                "within_5cm_5deg": within as f64 / band.len() as f64, "median_m": median(t),
            }))
        })
        .collect();
    serde_json::Value::Array(out)
}

/// How well the answers' scores sort their position errors: the sparsification curve
/// (median and p90 of the most confident fraction, by score and by the oracle that
/// knows the errors) and the share of the gap to the oracle that keeping the most
/// confident half closes at the 90th percentile (`confidence.gap_closed`'s definition).
fn summarise_confidence(rows: &[Row]) -> serde_json::Value {
    let scored: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.answer.confidence.is_some())
        .map(|r| (r.answer.score(), errors(r.truth, r.answered()).0))
        .collect();
    if scored.is_empty() {
        return serde_json::Value::Null;
    }
    let by_score = {
        let mut v = scored.clone();
        // Stable: ties keep the split's order, as numpy's stable argsort does.
        v.sort_by(|a, b| b.0.total_cmp(&a.0));
        v.into_iter().map(|(_, e)| e).collect::<Vec<f64>>()
    };
    let by_truth = {
        let mut v: Vec<f64> = scored.iter().map(|s| s.1).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let kept = |fraction: f64| ((fraction * scored.len() as f64).round() as usize).max(1);
    let curve: Vec<serde_json::Value> = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0]
        .iter()
        .map(|&f| {
            let n = kept(f);
            serde_json::json!({
                "fraction": f,
                "median_m": median(by_score[..n].to_vec()), "oracle_median_m": median(by_truth[..n].to_vec()),
                "p90_m": percentile(&by_score[..n], 90.0), "oracle_p90_m": percentile(&by_truth[..n], 90.0),
            })
        })
        .collect();
    let everything = percentile(&by_truth, 90.0);
    let confident = percentile(&by_score[..kept(0.5)], 90.0);
    let oracle = percentile(&by_truth[..kept(0.5)], 90.0);
    let geometry = rows
        .iter()
        .filter(|r| r.answer.confidence.as_ref().is_some_and(|c| c.basis == crate::confidence::Basis::Geometry))
        .count();
    serde_json::json!({
        "frames": scored.len(),
        "geometry_based": geometry,
        "gap_closed_p90_at_half": if everything > oracle { (everything - confident) / (everything - oracle) } else { f64::NAN },
        "p90_m_all": everything, "p90_m_most_confident_half": confident, "p90_m_oracle_half": oracle,
        "spearman_score_vs_error_m": spearman(&scored.iter().map(|s| -s.0).collect::<Vec<_>>(), &scored.iter().map(|s| s.1).collect::<Vec<_>>()),
        "sparsification": curve,
    })
}

/// Images of elsewhere: how many were refined, and the AUROC of the score between the
/// split's frames (positives) and them.
fn summarise_negatives(rows: &[Row], negatives: &[Row]) -> serde_json::Value {
    let positives: Vec<f64> = rows.iter().map(|r| r.answer.score()).filter(|s| s.is_finite()).collect();
    let others: Vec<f64> = negatives.iter().map(|r| r.answer.score()).filter(|s| s.is_finite()).collect();
    let refined = negatives.iter().filter(|r| r.refined()).count();
    serde_json::json!({
        "images": negatives.len(),
        "refined": refined,
        "refined_share": refined as f64 / negatives.len().max(1) as f64,
        "in_scene": negatives.iter().filter(|r| r.answer.confidence.as_ref().is_some_and(|c| c.in_scene)).count(),
        "auroc": auroc(&positives, &others),
    })
}

/// P(score of a positive > score of a negative), ties counting half (Mann-Whitney).
fn auroc(positives: &[f64], negatives: &[f64]) -> f64 {
    if positives.is_empty() || negatives.is_empty() {
        return f64::NAN;
    }
    let mut wins = 0.0;
    for p in positives {
        for n in negatives {
            wins += if p > n {
                1.0
            } else if p == n {
                0.5
            } else {
                0.0
            };
        }
    }
    wins / (positives.len() * negatives.len()) as f64
}

/// Spearman's rank correlation (average ranks for ties).
fn spearman(a: &[f64], b: &[f64]) -> f64 {
    fn ranks(x: &[f64]) -> Vec<f64> {
        let mut order: Vec<usize> = (0..x.len()).collect();
        order.sort_by(|&i, &j| x[i].total_cmp(&x[j]));
        let mut r = vec![0.0; x.len()];
        let mut at = 0;
        while at < order.len() {
            let mut end = at;
            while end + 1 < order.len() && x[order[end + 1]] == x[order[at]] {
                end += 1;
            }
            for &i in &order[at..=end] {
                r[i] = (at + end) as f64 / 2.0;
            }
            at = end + 1;
        }
        r
    }
    let (ra, rb) = (ranks(a), ranks(b));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let (ma, mb) = (mean(&ra), mean(&rb));
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let var = |v: &[f64], m: f64| v.iter().map(|x| (x - m).powi(2)).sum::<f64>();
    let denominator = (var(&ra, ma) * var(&rb, mb)).sqrt();
    if denominator > 0.0 {
        cov / denominator
    } else {
        f64::NAN
    }
}

/// numpy's default percentile (linear interpolation between the closest ranks), so
/// these reports and `effloc.refined`'s agree.
fn percentile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let at = q / 100.0 * (v.len() - 1) as f64;
    let (low, high) = (at.floor() as usize, at.ceil() as usize);
    v[low] + (v[high] - v[low]) * (at - low as f64)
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
    if let Some(bands) = s["by_distance_to_training"].as_array().filter(|b| !b.is_empty()) {
        println!(
            "\n| distance to the nearest training frame | frames | refined | within 5 cm / 5 deg | answered median |"
        );
        println!("| --- | --- | --- | --- | --- |");
        for b in bands {
            let to = b["to_m"].as_f64().map_or("...".to_string(), |v| format!("{v:.2} m"));
            println!(
                "| {:.2} m - {to} | {} | {:.1} % | {:.1} % | {:.4} m |",
                f(&b["from_m"]),
                b["frames"],
                100.0 * f(&b["refined_share"]),
                100.0 * f(&b["within_5cm_5deg"]),
                f(&b["median_m"])
            );
        }
    }
    let c = &s["confidence"];
    if !c.is_null() {
        println!(
            "\nconfidence ({} of {} built on geometry): keeping the most confident half moves the p90 position \
             error from {:.4} m to {:.4} m (oracle {:.4} m), {:.1} % of the gap closed; Spearman(score, error) {:.2}",
            c["geometry_based"],
            c["frames"],
            f(&c["p90_m_all"]),
            f(&c["p90_m_most_confident_half"]),
            f(&c["p90_m_oracle_half"]),
            100.0 * f(&c["gap_closed_p90_at_half"]),
            -f(&c["spearman_score_vs_error_m"])
        );
    }
    let n = &s["negatives"];
    if !n.is_null() {
        println!(
            "\nimages of elsewhere: {} of {} refined ({:.1} %), {} judged in the scene; AUROC of the score, \
             these frames against them: {:.4}",
            n["refined"],
            n["images"],
            100.0 * f(&n["refined_share"]),
            n["in_scene"],
            f(&n["auroc"])
        );
    }
}

fn write_csv(path: &Path, rows: &[Row]) -> anyhow::Result<()> {
    use std::fmt::Write as _;
    let mut out = String::from(
        "name,tx,ty,tz,qw,qx,qy,qz,reg_tx,reg_ty,reg_tz,reg_qw,reg_qx,reg_qy,reg_qz,pose_source,reason,\
         ans_tx,ans_ty,ans_tz,ans_qw,ans_qx,ans_qy,ans_qz,matches,inliers,reprojection_px,refine_ms,err_m,err_deg,\
         reg_err_m,reg_err_deg,cand_err_m,cand_err_deg,similarity,in_scene,sigma_m,sigma_deg,pass_gap_m,pass_gap_deg,\
         score,basis,expected_m,expected_deg,nearest_train_m,focal_ratio,plane_share,coverage,view_agreement\n",
    );
    for r in rows {
        let a = r.answered();
        let f = &r.answer.refinement;
        let c = r.answer.confidence.as_ref();
        let expected = c.and_then(|c| c.expected_error);
        let (source, reason) = match &f.outcome {
            Outcome::Refined { .. } => ("refined", String::new()),
            Outcome::Regressed(why) => ("regressed", why.label().to_string()),
        };
        let (em, ed) = errors(r.truth, a);
        let (rm, rd) = errors(r.truth, r.answer.regressed);
        let nums =
            |p: ([f64; 3], [f64; 4])| p.0.iter().chain(&p.1).map(|v| format!("{v:.6}")).collect::<Vec<_>>().join(",");
        let (cm, cd) = f.candidate.map_or((f64::NAN, f64::NAN), |c| errors(r.truth, c));
        writeln!(
            out,
            "{},{},{},{source},{reason},{},{},{},{:.3},{:.2},{em},{ed},{rm},{rd},{cm:.4},{cd:.3},{:.4},{},{:.6},{:.5},{:.6},{:.5},{},{},{:.6},{:.5},{:.4},{:.5},{:.4},{:.4},{:.4}",
            r.name,
            nums(r.truth),
            nums(r.answer.regressed),
            nums(a),
            f.matches,
            f.inliers,
            f.reprojection_error_px.unwrap_or(f64::NAN),
            f.elapsed_ms,
            c.map_or(f64::NAN, |c| c.nearest.similarity),
            c.is_none_or(|c| c.in_scene),
            f.uncertainty.map_or(f64::NAN, |u| u.position_m),
            f.uncertainty.map_or(f64::NAN, |u| u.rotation_deg),
            f.disagreement.map_or(f64::NAN, |d| d.0),
            f.disagreement.map_or(f64::NAN, |d| d.1),
            c.map_or(f64::NAN, |c| c.score),
            c.map_or("", |c| c.basis.label()),
            expected.map_or(f64::NAN, |e| e.position_m),
            expected.map_or(f64::NAN, |e| e.rotation_deg),
            r.nearest_train_m,
            f.focal_ratio.unwrap_or(f64::NAN),
            f.plane_share.unwrap_or(f64::NAN),
            f.coverage.unwrap_or(f64::NAN),
            f.view_agreement.unwrap_or(f64::NAN),
        )?;
    }
    std::fs::write(path, out).with_context(|| format!("cannot write {}", path.display()))
}
