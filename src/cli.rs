//! Command-line interface. Every `serve` flag also reads an `EFFLOC_*` variable.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

pub use crate::scenes::repository::Preload;

/// `--preload`'s values: the scenes layer's [`Preload`], parsed here (the layers below
/// the command line know nothing of clap).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PreloadArg {
    /// Every scene that fits under the resident cap, by name (new files too, while they
    /// fit); the rest on their first request.
    All,
    /// Only the default scene; every other on its first request (many scenes shared
    /// by pods behind a consistent-hashing balancer: each loads only its share).
    None,
}

impl From<PreloadArg> for Preload {
    fn from(arg: PreloadArg) -> Preload {
        match arg {
            PreloadArg::All => Preload::All,
            PreloadArg::None => Preload::None,
        }
    }
}

/// The command line (its help is the `about` below, not this comment).
#[derive(Debug, Parser)]
#[command(
    name = "effloc",
    version,
    about = "EffLoc camera relocalization: one frame in, a 6-DoF pose out.",
    long_about = "EffLoc camera relocalization service.\n\n\
          Serves an EffLoc ONNX model (exported by `python -m effloc.export`) over HTTP and gRPC with \
          dynamic batching on ONNX Runtime's CPU provider. Every size and statistic the preprocessing \
          needs is read from the model file's metadata."
)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve poses over HTTP (and gRPC) until SIGTERM / Ctrl-C.
    Serve(ServeArgs),
    /// Print one JSON pose per image, through the same pipeline as the server.
    Predict(PredictArgs),
    /// Print a model file's metadata and input/output signature.
    Inspect(InspectArgs),
    /// GET a probe path (exit 0 on 200): the container image's health check, no curl.
    Probe(ProbeArgs),
    /// Measure the in-process ceiling: decode/preprocess and inference CPU per image.
    Bench(BenchArgs),
    /// Scene maps for geometric refinement: build one from a recorded scene, or
    /// evaluate regressed and refined poses over a split.
    #[command(subcommand)]
    Map(MapCommand),
}

/// `effloc map`'s commands.
#[derive(Debug, Subcommand)]
pub enum MapCommand {
    /// Build a scene map (ORB features of the training frames, lifted to 3D by their
    /// registered depth) from a 7-Scenes-layout folder.
    Build(MapBuildArgs),
    /// Write a model that carries a map (its `effloc.map` metadata): what a model
    /// repository loads, swaps and serves as one file.
    Attach(MapAttachArgs),
    /// Relocalize every frame of a split through the service's pipeline (regression,
    /// then refinement against the model's map), and print Table I for both.
    Evaluate(MapEvaluateArgs),
    /// Calibrate the confidence of refined poses on held-out frames with ground truth
    /// (a walk neither the network nor the map saw), and write it into the model.
    Calibrate(MapCalibrateArgs),
}

/// `effloc map calibrate`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct MapCalibrateArgs {
    /// The model (--model, carrying its map) and the service's settings.
    #[command(flatten)]
    pub engine: EngineArgs,
    /// The scene's folder (any layout `map build` reads).
    #[arg(long)]
    pub data: PathBuf,
    /// The held-out frames to calibrate on (not the test split you will report).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Write the model with its calibration here (default: --model, replaced atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Also save the calibration as JSON (what `effloc map attach --confidence` takes).
    #[arg(long)]
    pub save: Option<PathBuf>,
}

/// `effloc map attach`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct MapAttachArgs {
    /// The scene's model (python -m effloc.export).
    #[arg(long)]
    pub model: PathBuf,
    /// Its map (effloc map build --scene <the model's scene>).
    #[arg(long)]
    pub map: PathBuf,
    /// The model with the map (any map it had, and that map's calibration, replaced).
    #[arg(long)]
    pub out: PathBuf,
    /// The refined poses' confidence calibrated with this map and model (the JSON
    /// `effloc map calibrate --save` wrote). Without it, refined poses answer the
    /// network's confidence until `effloc map calibrate` runs.
    #[arg(long)]
    pub confidence: Option<PathBuf>,
}

/// `effloc map build`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct MapBuildArgs {
    /// The scene's folder: 7-Scenes layout (seq-XX/frame-NNNNNN.{color,depth}.png and
    /// .pose.txt, TrainSplit.txt), a COLMAP text model (images/, sparse/0/images.txt
    /// and cameras.txt, train.txt; its camera is the map's), or Cambridge Landmarks'
    /// (dataset_train.txt, its camera from reconstruction.nvm). Use --geometry
    /// triangulate for the last two; their reconstruction's points (points3D.txt, the
    /// .nvm's) are checked against the poses and the camera before mapping.
    #[arg(long)]
    pub data: PathBuf,
    /// The frames to map.
    #[arg(long, default_value = "train")]
    pub split: String,
    /// The camera: a file `width height fx fy cx cy`, or `fx,fy,cx,cy` for the images'
    /// own size. Default: DATA/intrinsics.txt (the synthetic room writes it).
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Scene name the map records (the model's `effloc.scene`). Default: the folder's name.
    #[arg(long)]
    pub scene: Option<String>,
    /// Map every Nth frame of each walk only (1: all).
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Most ORB keypoints per frame.
    #[arg(long, default_value_t = 1000)]
    pub max_keypoints: usize,
    /// `depth`: every Nth mapped frame also carries its coarse view (a 40 x 30 grid's
    /// colours and depths, 6 kB), which checks a pose found on one flat picture against
    /// the scene around it (0: none; 2: 1.8 MB for 600 frames).
    #[arg(long, default_value_t = 2)]
    pub view_every: usize,
    /// Where the 3D points come from.
    #[arg(long, value_enum, default_value_t = MapGeometry::Depth)]
    pub geometry: MapGeometry,
    /// `triangulate`: frames each frame is matched with (the nearest by position that
    /// look the same way, at least --min-baseline-m away).
    /// (Defaults chosen on the shipped room's validation walk: models/RESULTS.md.)
    #[arg(long, default_value_t = 10)]
    pub neighbours: usize,
    /// `triangulate`: shortest distance between a frame and one it is matched with, metres.
    #[arg(long, default_value_t = 0.4)]
    pub min_baseline_m: f64,
    /// `triangulate`: smallest angle between the two rays of a kept point.
    #[arg(long, default_value_t = 6.0)]
    pub min_ray_angle_deg: f64,
    /// Where to write the map (.effmap).
    #[arg(long)]
    pub out: PathBuf,
}

/// `effloc map evaluate`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct MapEvaluateArgs {
    /// The model (--model, carrying its map: effloc map attach) and the service's settings.
    #[command(flatten)]
    pub engine: EngineArgs,
    /// The scene's folder (any layout `map build` reads), whose split is evaluated.
    #[arg(long)]
    pub data: PathBuf,
    /// The frames to evaluate.
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Evaluate only the first N frames of the split.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Write one row per frame (truth, regressed and refined poses, outcome) here.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Print the summary as JSON instead of markdown.
    #[arg(long)]
    pub json: bool,
    /// Frames of another scene: count how many of them refinement accepts (none should be).
    #[arg(long)]
    pub out_of_scene: bool,
    /// A folder of images of elsewhere (searched recursively; depth maps skipped): how
    /// many are refined, and how well the confidence tells them from the split's frames
    /// (AUROC).
    #[arg(long)]
    pub negatives: Option<PathBuf>,
    /// Use at most this many of the negatives (spread over the sorted list).
    #[arg(long, default_value_t = 400)]
    pub negatives_limit: usize,
    /// Write one row per negative image here (the columns of `--csv`; no ground truth, so
    /// its pose and error columns are NaN): which images of elsewhere got how far, and why.
    #[arg(long, requires = "negatives")]
    pub negatives_csv: Option<PathBuf>,
    /// Send every frame with this camera (fx,fy,cx,cy, as a request's `intrinsics`)
    /// instead of the map's: what a miscalibrated client gets.
    #[arg(long)]
    pub intrinsics: Option<String>,
}

/// Where a map's 3D points come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MapGeometry {
    /// Each frame's registered depth map (frame-NNNNNN.depth.png).
    Depth,
    /// Matches between neighbouring frames triangulated from their known poses (no
    /// depth needed: 7-Scenes without rendered depth, Cambridge, a COLMAP model's images).
    Triangulate,
}

/// A scene's refinement when a request does not say.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum RefineDefault {
    /// Refine (scenes whose model carries a map).
    On,
    /// Answer the regressed pose.
    Off,
}

/// The geometric refinement's settings (defaults measured on the shipped room).
#[derive(Debug, Clone, Args)]
pub struct RefineArgs {
    /// Whether poses of scenes whose model carries a map are refined when a request
    /// does not say (HTTP `?refine=true|false`, gRPC `refine`).
    #[arg(long, env = "EFFLOC_REFINE", value_enum, default_value = "on")]
    pub refine: RefineDefault,
    /// Refinements run at once, one thread each (their own pool: the regressed path
    /// keeps its cores' share).
    #[arg(long, env = "EFFLOC_REFINE_WORKERS", default_value_t = 1)]
    pub refine_workers: usize,
    /// Threads a refinement's matching may use when its request is the only one in
    /// the service (the cores are idle then, once the network has answered); under
    /// load it uses its own. Default: the machine's cores; 1: never more than its own.
    #[arg(long, env = "EFFLOC_REFINE_ALONE_THREADS")]
    pub refine_alone_threads: Option<usize>,
    /// Mapped frames nearest the pose matched in each pass.
    #[arg(long, env = "EFFLOC_REFINE_FRAMES", default_value_t = 5)]
    pub refine_frames: usize,
    /// Fewest PnP inliers of a refined pose.
    #[arg(long, env = "EFFLOC_REFINE_MIN_INLIERS", default_value_t = 30)]
    pub refine_min_inliers: usize,
    /// Smallest share of the matches a refined pose's inliers must be.
    #[arg(long, env = "EFFLOC_REFINE_MIN_INLIER_RATIO", default_value_t = 0.33)]
    pub refine_min_inlier_ratio: f64,
    /// Largest relative difference between the focal length a refined pose's inliers
    /// ask for and the camera's (1 or more: no check).
    #[arg(long, env = "EFFLOC_REFINE_MAX_FOCAL_ERROR", default_value_t = 0.05)]
    pub refine_max_focal_error: f64,
    /// Smallest share of the image (an 8 x 6 grid's cells) that a refined pose's
    /// inliers must cover where they lie on one plane (0: no check): a flat picture
    /// that hangs in another scene too is otherwise matched from there.
    #[arg(long, env = "EFFLOC_REFINE_MIN_PLANAR_COVERAGE", default_value_t = 0.26)]
    pub refine_min_planar_coverage: f64,
    /// Least agreement between the image and the mapped views around a refined pose
    /// (`refinement.view_agreement`) where its inliers lie on one plane (0: no check;
    /// maps without views are not checked): the same picture hanging elsewhere brings
    /// other surroundings.
    #[arg(long, env = "EFFLOC_REFINE_MIN_VIEW_AGREEMENT", default_value_t = 0.80)]
    pub refine_min_view_agreement: f64,
    /// Where the mapped frames near the regressed pose give no pose, match this many
    /// frames whose views look most like the image instead (0: never; maps without
    /// views: never).
    #[arg(long, env = "EFFLOC_REFINE_FRAMES_BY_LOOK", default_value_t = 5)]
    pub refine_frames_by_look: usize,
    /// Where the network's `in_scene` must hold for a pose to be refined.
    #[arg(long, env = "EFFLOC_REFINE_REQUIRE_IN_SCENE", value_enum, default_value_t = InSceneGateArg::Never)]
    pub refine_require_in_scene: InSceneGateArg,
    /// RANSAC's inlier threshold, pixels.
    #[arg(long, env = "EFFLOC_REFINE_THRESHOLD_PX", default_value_t = 4.0)]
    pub refine_threshold_px: f32,
    /// Farthest a refined pose may lie from the regressed one, metres.
    #[arg(long, env = "EFFLOC_REFINE_MAX_SHIFT_M", default_value_t = 4.0)]
    pub refine_max_shift_m: f64,
    /// Largest turn of a refined pose from the regressed one, degrees (180: none; the
    /// network sometimes confuses opposite walls, and the refined pose is then right).
    #[arg(long, env = "EFFLOC_REFINE_MAX_TURN_DEG", default_value_t = 180.0)]
    pub refine_max_turn_deg: f64,
}

impl RefineArgs {
    /// The refinement's parameters: these flags over the measured defaults.
    pub fn params(&self) -> crate::geometry::RefineParams {
        let d = crate::geometry::RefineParams::default();
        crate::geometry::RefineParams {
            frames_by_pose: self.refine_frames,
            min_inliers: self.refine_min_inliers,
            min_inlier_ratio: self.refine_min_inlier_ratio,
            max_focal_error: self.refine_max_focal_error,
            min_planar_coverage: self.refine_min_planar_coverage,
            min_view_agreement: self.refine_min_view_agreement,
            frames_by_look: self.refine_frames_by_look,
            require_in_scene: self.refine_require_in_scene.into(),
            pnp: crate::geometry::pnp::PnpParams { threshold_px: self.refine_threshold_px, ..d.pnp },
            max_shift_m: self.refine_max_shift_m,
            max_turn_deg: self.refine_max_turn_deg,
            ..d
        }
    }
}

/// Where the network's judgement of a frame (`in_scene`) gates its refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum InSceneGateArg {
    /// Every refined pose needs it; a frame judged out of scene costs no refinement
    /// work (`true` is read as this).
    #[value(alias = "true")]
    Always,
    /// Only a pose whose inliers lie on one plane needs it: a flat picture does not
    /// tell a place from another that hangs the same picture, inliers in depth do.
    Planar,
    /// Never: the geometry's checks alone decide (`false` is read as this).
    #[value(alias = "false")]
    Never,
}

impl From<InSceneGateArg> for crate::geometry::InSceneGate {
    fn from(gate: InSceneGateArg) -> Self {
        match gate {
            InSceneGateArg::Always => Self::Always,
            InSceneGateArg::Planar => Self::Planar,
            InSceneGateArg::Never => Self::Never,
        }
    }
}

/// Which pose the service answers (scenes with a scene index).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PoseSource {
    /// The network's.
    Regressed,
    /// The network's position with the nearest training frame's orientation, which on
    /// the shipped room cut the median rotation error from 23.7 to 15.0 deg at the
    /// same position error (models/RESULTS.md, "The fused pose").
    Fused,
}

/// How JPEGs are decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum JpegDecoding {
    /// At a reduced DCT scale (n/8, shorter side kept >= the model's resize), ~1.8x
    /// cheaper at 1280x960; on the trained synthetic room it moved served poses by
    /// 0.001-0.003 m / 0.12-0.18 deg (median), far inside training's run-to-run noise
    /// (BENCHMARKS.md).
    DctScaled,
    /// Pixels identical to the PyTorch reference's.
    Exact,
}

/// What a frame's EXIF orientation does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ExifOrientation {
    /// As the PyTorch reference (torchvision never reads it), so served poses match a
    /// model trained the usual way.
    Ignore,
    /// Turn each frame upright first, as Pillow's ImageOps.exif_transpose, for models
    /// trained on upright frames.
    Apply,
}

/// The logs' format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum LogFormat {
    /// Lines for a terminal.
    Text,
    /// One JSON object a line, for a log collector.
    Json,
}

/// Where ONNX Runtime is found.
#[derive(Debug, Clone, Args)]
pub struct RuntimeArgs {
    /// ONNX Runtime shared library. Default: $ORT_DYLIB_PATH, then
    /// ./.cache/onnxruntime/libonnxruntime.so, then beside the executable and ../lib.
    #[arg(long, env = "EFFLOC_ONNXRUNTIME_LIB")]
    pub onnxruntime_lib: Option<PathBuf>,
}

/// The model or scenes, and how the service runs them: what `serve`, `predict` and
/// the `map` commands' evaluations share.
#[derive(Debug, Clone, Args)]
pub struct EngineArgs {
    /// EffLoc ONNX model file: one scene.
    #[arg(long, env = "EFFLOC_MODEL", default_value = "models/effloc.onnx", conflicts_with = "models")]
    pub model: PathBuf,
    /// Folder of EffLoc ONNX files, one scene each (named by the file's
    /// `effloc.scene` metadata): the model repository. Files added, changed or
    /// removed while serving are loaded, swapped in or removed (see
    /// --poll-interval-ms, SIGHUP, POST /v1/models/{scene}/reload).
    #[arg(long, env = "EFFLOC_MODELS")]
    pub models: Option<PathBuf>,
    /// The scene of `POST /v1/relocalize` and `/relocalize`. Default: the only scene,
    /// when there is one.
    #[arg(long, env = "EFFLOC_DEFAULT_SCENE")]
    pub default_scene: Option<String>,
    /// Inference workers: batches run at once, all on each scene version's one worker
    /// session (2 x 1 thread measured ~18% more throughput than 1 x 2 threads on 2 cores).
    #[arg(long, env = "EFFLOC_INFERENCE_WORKERS", default_value_t = 2)]
    pub inference_workers: usize,
    /// ONNX Runtime intra-op threads of the workers' session (each worker's run).
    #[arg(long, env = "EFFLOC_INTRA_THREADS", default_value_t = 1)]
    pub intra_threads: usize,
    /// Intra-op threads of the lone-request session (one per scene version, sharing its
    /// weights), which runs a lone request (a batch of one, nothing else queued or
    /// running) on every core the workers use; its threads are one pool shared by every
    /// scene. Default: workers x intra-op threads; 0 (or <= --intra-threads): no such
    /// session, and each version's one session owns its weights: a full-EffLoc fp32
    /// scene costs 58 MiB instead of 72 and a lone request takes ~20 % longer
    /// (BENCHMARKS.md, "What a scene costs"). INT8 versions never have one (two INT8
    /// sessions cannot share their repacked weights). Under load the workers' session
    /// runs everything.
    #[arg(long, env = "EFFLOC_LONE_REQUEST_THREADS")]
    pub lone_request_threads: Option<usize>,
    /// Let ONNX Runtime's idle threads spin-wait (steals cores from decoding).
    #[arg(long, env = "EFFLOC_SPINNING", default_value_t = false)]
    pub spinning: bool,
    /// Most images per inference batch (4 measured best at 16 clients on 2 cores:
    /// same CPU per image as 8, lower tail latency; see BENCHMARKS.md).
    #[arg(long, env = "EFFLOC_MAX_BATCH", default_value_t = 4)]
    pub max_batch: usize,
    /// Longest wait, from the oldest request's arrival, for a short batch to fill.
    /// 0 (measured): under load batches fill from the backlog anyway, and a lone
    /// request does not wait.
    #[arg(long, env = "EFFLOC_MAX_DELAY_MS", default_value_t = 0)]
    pub max_delay_ms: u64,
    /// Requests each scene admits at once (uploading, decoding, queued or running); more get
    /// 503. Per scene, so a saturated scene cannot refuse a quiet one's requests.
    #[arg(long, env = "EFFLOC_QUEUE_CAPACITY", default_value_t = 64)]
    pub queue_capacity: usize,
    /// Images decoded and preprocessed in parallel (all scenes together; waiting
    /// scenes take turns).
    #[arg(long, env = "EFFLOC_PREPROCESS_WORKERS", default_value_t = 2)]
    pub preprocess_workers: usize,
    /// Largest image accepted, in pixels (checked from the header, before decoding).
    #[arg(long, env = "EFFLOC_MAX_PIXELS", default_value_t = 50_000_000)]
    pub max_pixels: u64,
    /// Smallest accepted shorter side, in pixels.
    #[arg(long, env = "EFFLOC_MIN_IMAGE_SIDE", default_value_t = 32)]
    pub min_image_side: u32,
    /// How JPEGs are decoded.
    #[arg(long, env = "EFFLOC_JPEG_DECODING", value_enum, default_value = "dct-scaled")]
    pub jpeg_decoding: JpegDecoding,
    /// EXIF orientation (phones store frames sideways and say so).
    #[arg(long, env = "EFFLOC_EXIF_ORIENTATION", value_enum, default_value = "ignore")]
    pub exif_orientation: ExifOrientation,
    /// Older spelling of `--jpeg-decoding dct-scaled` (now the default).
    #[arg(long, hide = true)]
    pub dct_scaling: bool,
    /// Refuse frames that do not look like the scene (confidence `in_scene` false)
    /// with 422 `out_of_scene` (gRPC INVALID_ARGUMENT) and their score, instead of a
    /// pose: for fleets that prefer no answer to a wrong one. Only scenes whose model
    /// has a scene index (python -m effloc.index) judge this; others always answer.
    #[arg(long, env = "EFFLOC_REFUSE_OUT_OF_SCENE")]
    pub refuse_out_of_scene: bool,
    /// Which pose to answer for scenes with a scene index.
    #[arg(long, env = "EFFLOC_POSE", value_enum, default_value = "regressed")]
    pub pose: PoseSource,
    /// Bytes admitted requests may hold at once: bodies (from their declared size, before
    /// they are read), decoded frames, tensors. Beyond it, 503 + Retry-After. Default: a
    /// quarter of the memory limit (the container's cgroup limit, else the machine's).
    #[arg(long, env = "EFFLOC_MAX_INFLIGHT_BYTES")]
    pub max_inflight_bytes: Option<usize>,
    /// Largest model file loaded; larger ones are refused (the scene reports the error)
    /// before they are read. A model folder also refuses links that lead outside it.
    #[arg(long, env = "EFFLOC_MAX_MODEL_BYTES", default_value_t = 1 << 30)]
    pub max_model_bytes: u64,
    /// What the scenes in memory may hold together; a scene not resident loads on its
    /// first request, evicting the least recently used idle scenes to make room. Each
    /// scene counts 1.6 x its file + 8 MiB (measured: 72 MiB for the 50 MiB full-EffLoc
    /// fp32 file, 65 MiB for the 36 MiB INT8 one; BENCHMARKS.md "Many scenes"). Default:
    /// half the memory limit
    /// (the container's cgroup limit, else the machine's).
    #[arg(long, env = "EFFLOC_MAX_RESIDENT_BYTES")]
    pub max_resident_bytes: Option<u64>,
    /// Which scenes start-up loads before /readyz says ready. all: every scene that fits
    /// under --max-resident-bytes, by name (and, later, new files while they fit); none:
    /// only the default scene, the rest on their first request (pods that share a
    /// folder behind a consistent-hashing balancer, each serving its share).
    #[arg(long, env = "EFFLOC_PRELOAD", value_enum, default_value = "all")]
    pub preload: PreloadArg,
    /// Folder where each version's optimised model is kept, so a scene loaded again
    /// (after an eviction or a restart) is not optimised again: a full-EffLoc load then
    /// takes ~0.8 s instead of ~1.5 (BENCHMARKS.md, "Loading a scene"). This machine's and
    /// this user's only (the entries suit this CPU and ONNX Runtime build; a folder others
    /// may write is not used). Default: effloc-optimized-<uid> in the temporary folder.
    #[arg(long, env = "EFFLOC_OPTIMIZED_CACHE")]
    pub optimized_cache: Option<PathBuf>,
    /// Bytes the optimised-model cache may hold (least recently used entries go first;
    /// an entry is about the model file's size). 0: no cache, every load optimises.
    #[arg(long, env = "EFFLOC_OPTIMIZED_CACHE_BYTES", default_value_t = 1 << 30)]
    pub optimized_cache_bytes: u64,
    /// Scene loads that may run at once (start-up's, loads on request, reloads); more
    /// wait their turn. Each holds its file and ONNX Runtime's graph, 2-3 x the file, on
    /// top of what --max-resident-bytes counts; a first load's optimisation keeps one
    /// core busy. Default: the cores.
    #[arg(long, env = "EFFLOC_MAX_CONCURRENT_LOADS")]
    pub max_concurrent_loads: Option<usize>,
    /// Cold scene loads that evict another scene requests may start a minute (a burst
    /// of a quarter of them at once; loads into free room under --max-resident-bytes
    /// are not counted); beyond, a request for a scene that is not resident is answered
    /// 503 `scene_loading` with Retry-After, and loads and evicts nothing. 0: unbounded.
    #[arg(long, env = "EFFLOC_MAX_COLD_LOADS_PER_MINUTE", default_value_t = 60)]
    pub max_cold_loads_per_minute: u32,
    /// Time a request may take from arrival to answer.
    #[arg(long, env = "EFFLOC_REQUEST_TIMEOUT_MS", default_value_t = 10_000)]
    pub request_timeout_ms: u64,
    /// The geometric refinement's settings.
    #[command(flatten)]
    pub refine: RefineArgs,
    /// Where ONNX Runtime is found.
    #[command(flatten)]
    pub runtime: RuntimeArgs,
}

impl EngineArgs {
    /// Intra-op threads of the lone-request session (default: every worker's).
    pub(crate) fn lone_threads(&self) -> usize {
        self.lone_request_threads.unwrap_or(self.inference_workers * self.intra_threads)
    }

    /// The intra-op pool the lone-request sessions of every scene share.
    pub(crate) fn shared_pool(&self) -> crate::engine::runtime::SharedPool {
        crate::engine::runtime::SharedPool { intra_threads: self.lone_threads().max(1), spinning: self.spinning }
    }
}

/// `effloc serve`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// The model or scenes, and how they run.
    #[command(flatten)]
    pub engine: EngineArgs,
    /// HTTP listen address.
    #[arg(long, env = "EFFLOC_ADDR", default_value = "0.0.0.0:8080")]
    pub addr: SocketAddr,
    /// gRPC listen address.
    #[arg(long, env = "EFFLOC_GRPC_ADDR", default_value = "0.0.0.0:50051")]
    pub grpc_addr: SocketAddr,
    /// A second HTTP listen address for /metrics and the admin routes (then no longer
    /// on --addr), e.g. 127.0.0.1:9090 or a port only the cluster reaches. The probes
    /// and GET /v1/models answer on both (there behind the admin token, when set).
    #[arg(long, env = "EFFLOC_ADMIN_ADDR")]
    pub admin_addr: Option<SocketAddr>,
    /// File holding the bearer token the relocalization API (HTTP and gRPC) then
    /// requires; the probes, /openapi.yaml and gRPC health stay open. TLS belongs to the
    /// ingress.
    #[arg(long, env = "EFFLOC_API_TOKEN_FILE")]
    pub api_token_file: Option<PathBuf>,
    /// Connections open at once, on each listener (HTTP, admin, gRPC); at the cap new
    /// ones wait in the kernel's backlog until one closes.
    #[arg(long, env = "EFFLOC_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Uploads (HTTP relocalizations, gRPC Relocalize calls and streams) one client
    /// address may have arriving at once; more are refused 429 / RESOURCE_EXHAUSTED
    /// `too_many_uploads` before they are admitted. The default, half of the default
    /// --queue-capacity, keeps one slow client from holding a scene's whole queue; a
    /// backend that sends more frames at once from one address needs more. 0:
    /// unbounded (behind a balancer, whose address every upload has: bound them there).
    #[arg(long, env = "EFFLOC_MAX_UPLOADS_PER_PEER", default_value_t = 32)]
    pub max_uploads_per_peer: usize,
    /// Bytes one client address's uploads may have reserved while they arrive (HTTP
    /// bodies' declared sizes, gRPC messages' while they arrive); beyond, 429 /
    /// RESOURCE_EXHAUSTED `too_many_uploads`. Default: a quarter of --max-inflight-bytes,
    /// so a few slow clients cannot hold the whole budget. 0: unbounded.
    #[arg(long, env = "EFFLOC_MAX_UPLOAD_BYTES_PER_PEER")]
    pub max_upload_bytes_per_peer: Option<u64>,
    /// Time a client may take to send a request's headers, counted from when its
    /// connection is ready for one: a slow (or trickling) client is disconnected after
    /// it, and so is an HTTP keep-alive connection (HTTP/1 or h2c) left idle that long.
    /// On every listener a new connection that has begun no request by then (say, one
    /// that sent only the HTTP/2 preface) is closed.
    #[arg(long, env = "EFFLOC_HEADER_TIMEOUT_MS", default_value_t = 10_000)]
    pub header_timeout_ms: u64,
    /// A gRPC connection with no call in progress for this long is closed (GOAWAY;
    /// clients reconnect when they next call).
    #[arg(long, env = "EFFLOC_GRPC_IDLE_TIMEOUT_MS", default_value_t = 120_000)]
    pub grpc_idle_timeout_ms: u64,
    /// A gRPC connection is closed gracefully at this age (GOAWAY; its streams end after
    /// the frames they took), so a load balancer can spread long-lived clients over new
    /// pods. 0: no limit.
    #[arg(long, env = "EFFLOC_GRPC_MAX_CONNECTION_AGE_MS", default_value_t = 300_000)]
    pub grpc_max_connection_age_ms: u64,
    /// After --grpc-max-connection-age-ms, how long calls still in progress get before
    /// the connection is dropped.
    #[arg(long, env = "EFFLOC_GRPC_MAX_CONNECTION_AGE_GRACE_MS", default_value_t = 30_000)]
    pub grpc_max_connection_age_grace_ms: u64,
    /// Longest an answer may wait for its client to take its bytes (an HTTP/2 window
    /// left at 0, a socket nobody reads), on every listener: then the connection is
    /// dropped and what its requests held is given back (nginx's `send_timeout`).
    #[arg(long, env = "EFFLOC_SEND_TIMEOUT_MS", default_value_t = 10_000)]
    pub send_timeout_ms: u64,
    /// HTTP/2 (gRPC, h2c): requests one connection may have open at once, advertised
    /// as SETTINGS_MAX_CONCURRENT_STREAMS.
    #[arg(long, env = "EFFLOC_HTTP2_MAX_CONCURRENT_STREAMS", default_value_t = 100)]
    pub http2_max_concurrent_streams: u32,
    /// HTTP/2: a PING this often on each connection; a peer that does not answer
    /// within --http2-keepalive-timeout-ms is disconnected (it vanished).
    #[arg(long, env = "EFFLOC_HTTP2_KEEPALIVE_INTERVAL_MS", default_value_t = 30_000)]
    pub http2_keepalive_interval_ms: u64,
    /// HTTP/2: how long a PING's answer may take before the peer is disconnected.
    #[arg(long, env = "EFFLOC_HTTP2_KEEPALIVE_TIMEOUT_MS", default_value_t = 10_000)]
    pub http2_keepalive_timeout_ms: u64,
    /// Serve gRPC server reflection (grpcurl's `list` / `describe` without the .proto
    /// file). Off by default: it tells any caller the whole API surface.
    #[arg(long, env = "EFFLOC_GRPC_REFLECTION")]
    pub grpc_reflection: bool,
    /// Bytes a second an HTTP upload must keep up with, on average, after its first
    /// second; slower, it is ended with 408 `body_too_slow` and its reserved bytes go
    /// back to the budget (a trickling client cannot hold them for the request timeout).
    #[arg(long, env = "EFFLOC_MIN_UPLOAD_RATE", default_value_t = 64 * 1024)]
    pub min_upload_rate: u64,
    /// Largest request body (and gRPC message), in bytes.
    #[arg(long, env = "EFFLOC_MAX_BODY_BYTES", default_value_t = 16 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Warm-up inferences per session (at batch 1 and max-batch) before readiness.
    #[arg(long, env = "EFFLOC_WARMUP_RUNS", default_value_t = 1)]
    pub warmup_runs: usize,
    /// How often the model files are checked for changes, in milliseconds (a
    /// changed file is loaded, warmed up and swapped in; 0: only on SIGHUP and
    /// POST /v1/models/{scene}/reload).
    #[arg(long, env = "EFFLOC_POLL_INTERVAL_MS", default_value_t = 5_000)]
    pub poll_interval_ms: u64,
    /// File holding the bearer token of the admin routes (POST
    /// /v1/models/{scene}/reload). Without it those routes answer 403.
    #[arg(long, env = "EFFLOC_ADMIN_TOKEN_FILE")]
    pub admin_token_file: Option<PathBuf>,
    /// The logs' format (on stderr; RUST_LOG sets the level).
    #[arg(long, env = "EFFLOC_LOG_FORMAT", value_enum, default_value = "text")]
    pub log_format: LogFormat,
}

/// `effloc predict`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct PredictArgs {
    /// The model or scenes, and how they run.
    #[command(flatten)]
    pub engine: EngineArgs,
    /// The scene to relocalize in (with --models). Default: the default scene.
    #[arg(long)]
    pub scene: Option<String>,
    /// JPEG or PNG files.
    #[arg(required = true)]
    pub images: Vec<PathBuf>,
}

/// `effloc probe`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct ProbeArgs {
    /// What to GET: http://host:port/path.
    #[arg(default_value = "http://127.0.0.1:8080/livez")]
    pub url: String,
    /// Whole probe's deadline: connect, send, first line of the answer.
    #[arg(long, default_value_t = 2000)]
    pub timeout_ms: u64,
}

/// `effloc inspect`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct InspectArgs {
    /// EffLoc ONNX model file.
    pub model: PathBuf,
    /// Where ONNX Runtime is found.
    #[command(flatten)]
    pub runtime: RuntimeArgs,
}

/// `effloc bench`'s arguments.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// EffLoc ONNX model file.
    #[arg(long, default_value = "models/effloc.onnx")]
    pub model: PathBuf,
    /// Folder with the benchmark frames (the test fixtures).
    #[arg(long, default_value = "tests/fixtures")]
    pub frames: PathBuf,
    /// Print the report as JSON instead of markdown.
    #[arg(long)]
    pub json: bool,
    /// Where ONNX Runtime is found.
    #[command(flatten)]
    pub runtime: RuntimeArgs,
}
