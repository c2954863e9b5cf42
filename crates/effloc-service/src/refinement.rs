//! The service's refinement stage: a regressed pose, the frame's bytes and the
//! scene's map in; the refined pose (or the regressed one, with the reason) out.
//!
//! It runs on its own bounded pool: `places` steps at once, each on a dedicated rayon
//! pool of as many threads (ORB's pyramid levels run on it), so a burst of
//! refinements waits for a place instead of taking the cores the decoders and the
//! inference workers need, and the regressed path keeps its latency. A refinement is
//! two steps, each taking a place for its own work only: the frame's features (a
//! full-size decode and ORB), which need nothing from the network and so run beside
//! it where the gate allows, then matching and PnP from the regressed pose.

use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use tokio::sync::Semaphore;

use crate::occupancy::Occupancy;
use crate::RefineConfig;
use effloc_core::memory::Reservation;
use effloc_core::pose::Pose;
use effloc_geometry::features::{self, Features};
use effloc_geometry::refine::{self, Refinement};
use effloc_geometry::view::Sketch;
use effloc_geometry::{GreyImage, Intrinsics, IntrinsicsError, RefineParams, Rejection, SceneMap};
use effloc_image::decode::{decode_rgb, ImageLimits, JpegScaling};

/// Whether a request wants its pose refined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RefineMode {
    /// The server's default (`--refine`).
    #[default]
    SceneDefault,
    /// Refine (where the scene has a map).
    On,
    /// Answer the regressed pose.
    Off,
}

/// What a request says about refinement: whether, and its camera.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefineRequest {
    /// Refine or not.
    pub mode: RefineMode,
    /// fx, fy, cx, cy for the image as sent; default: the map's camera, scaled to the
    /// image's size.
    pub intrinsics: Option<[f64; 4]>,
}

impl RefineRequest {
    /// `fx,fy,cx,cy` as a query parameter gives it: four positive finite numbers
    /// (whether the principal point lies inside the image is checked once the image's
    /// size is known).
    pub fn parse_intrinsics(text: &str) -> Result<[f64; 4], IntrinsicsError> {
        // Any image large enough for the principal point: only the values are checked here.
        let k = Intrinsics::parse_for(text, u32::MAX / 2, u32::MAX / 2)?;
        Ok([k.fx, k.fy, k.cx, k.cy])
    }
}

/// Why a refinement gave no verdict.
#[derive(Debug, thiserror::Error)]
pub enum RefineError {
    /// The request's camera cannot be this image's (400).
    #[error("{0}")]
    Intrinsics(#[from] IntrinsicsError),
    /// It could not run (its task failed, the image did not decode again): the regressed
    /// pose answers, the cause goes to the log.
    #[error("refinement failed: {0}")]
    Failed(String),
}

/// The stage: its places, its threads and the refinement's settings.
pub struct RefineStage {
    places: Arc<Semaphore>,
    pool: Arc<rayon::ThreadPool>,
    params: RefineParams,
    /// Refine when a request does not say (scenes with a map only).
    default_on: bool,
    limits: ImageLimits,
    /// Matching's threads for a request alone in the pipeline, read from `occupancy`.
    alone_threads: usize,
    occupancy: Occupancy,
}

/// Threads a refinement's matching may use: `alone_threads` for the only request in
/// the pipeline (at one client the cores are idle once the network has answered, and
/// matching is what is left), its own thread otherwise (under load every core has a
/// decode, an inference or another refinement to run, and taking one would cost them).
pub fn matching_threads(alone_threads: usize, requests_in_pipeline: usize) -> usize {
    if requests_in_pipeline <= 1 {
        alone_threads.max(1)
    } else {
        1
    }
}

impl RefineStage {
    /// `config.workers` refinements at once, each on its own thread of the stage's
    /// pool; `occupancy`: the requests in the pipeline, which say when a refinement's
    /// matching may take more threads.
    pub fn new(config: RefineConfig, occupancy: Occupancy) -> RefineStage {
        let places = config.workers.max(1);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(places)
            .thread_name(|i| format!("effloc-refine-{i}"))
            .build()
            .expect("the refinement threads start");
        RefineStage {
            places: Arc::new(Semaphore::new(places)),
            pool: Arc::new(pool),
            params: config.params,
            default_on: config.default_on,
            limits: config.limits,
            alone_threads: config.alone_threads,
            occupancy,
        }
    }

    /// Whether this request, for a scene with or without a map, is refined.
    pub fn wanted(&self, request: &RefineRequest) -> bool {
        match request.mode {
            RefineMode::SceneDefault => self.default_on,
            RefineMode::On => true,
            RefineMode::Off => false,
        }
    }

    /// Whether a frame's features may be extracted before the network has judged it:
    /// with every gate but `always`, no frame is refused before matching, so the
    /// decode and ORB can run while the network does (the service's overlap).
    pub fn extracts_early(&self) -> bool {
        !self.params.require_in_scene.refuses_unmatched(Some(false))
    }

    /// Decodes `image` at full size and extracts its features for `map`, on a place of
    /// the stage; needs nothing from the network, so it can run beside it. `second_decode`:
    /// the budget's bytes for this decode where the frame's own reservation is still
    /// held by the network's (given back when the decode ends).
    pub async fn features(
        &self,
        map: Arc<SceneMap>,
        image: Bytes,
        request: RefineRequest,
        second_decode: Option<Reservation>,
    ) -> Result<FrameFeatures, RefineError> {
        let limits = self.limits;
        self.on_a_place(move || {
            let _reservation = second_decode;
            frame_features(&map, &image, &request, &limits)
        })
        .await?
    }

    /// Refines `prior` against `map`. `early`: the frame's features if they were
    /// extracted beside the network (else they are extracted here); `extra`: mapped
    /// frames to match first (the network's nearest training frame); `in_scene`: the
    /// network's judgement. Waits for a place; the caller's deadline bounds the wait.
    #[allow(clippy::too_many_arguments)]
    pub async fn refine(
        &self,
        map: Arc<SceneMap>,
        early: Option<Result<FrameFeatures, RefineError>>,
        image: Bytes,
        request: RefineRequest,
        prior: Pose,
        extra: Vec<usize>,
        in_scene: Option<bool>,
    ) -> Result<Refinement, RefineError> {
        if self.params.require_in_scene.refuses_unmatched(in_scene) {
            // Refused whatever the geometry says: no place taken, no work done.
            return Ok(Refinement::kept(Rejection::OutOfScene));
        }
        let frame = match early {
            Some(frame) => frame?,
            None => self.features(map.clone(), image, request, None).await?,
        };
        let FrameFeatures { camera, width, height, features, sketch, elapsed_ms } = frame;
        let (Some(k), Some(features)) = (camera, features) else {
            return Ok(Refinement::kept(Rejection::UnknownCamera { width, height }));
        };
        let (params, alone_threads, occupancy) = (self.params, self.alone_threads, self.occupancy.clone());
        self.on_a_place(move || {
            let started = Instant::now();
            // Read when the work starts, not when the request began to wait for a place.
            let params = RefineParams { matching_threads: matching_threads(alone_threads, occupancy.now()), ..params };
            let o = prior.orientation;
            let (position, orientation) = (prior.position, [o.w, o.x, o.y, o.z]);
            let mut refinement =
                refine::refine(&map, &features, sketch.as_ref(), &k, position, orientation, &extra, in_scene, &params);
            refinement.elapsed_ms = elapsed_ms + started.elapsed().as_secs_f64() * 1e3;
            refinement
        })
        .await
    }

    /// Runs `work` on the stage's threads once a place is free.
    async fn on_a_place<T: Send + 'static>(&self, work: impl FnOnce() -> T + Send + 'static) -> Result<T, RefineError> {
        let place = self.places.clone().acquire_owned().await.map_err(|e| RefineError::Failed(e.to_string()))?;
        let pool = self.pool.clone();
        // A dropped JoinHandle does not stop the task: the place goes with it, so no
        // more refinements run than places even when their callers have gone.
        tokio::task::spawn_blocking(move || {
            let _place = place;
            pool.install(work)
        })
        .await
        .map_err(|e| RefineError::Failed(format!("refinement task failed: {e}")))
    }
}

/// What refinement needs of the frame itself: its camera and its features.
pub struct FrameFeatures {
    /// The frame's camera; `None` for an image of another shape than the map's
    /// without a camera of its own (no features are then extracted).
    camera: Option<Intrinsics>,
    width: u32,
    height: u32,
    features: Option<Features>,
    /// Its coarse view on the map's grid, where the map carries views.
    sketch: Option<Sketch>,
    /// The decode and the extraction, milliseconds.
    elapsed_ms: f64,
}

/// The camera of an image of `width` x `height`: the request's (an error if it cannot
/// be this image's), or the map's scaled to it; `None` for another aspect ratio.
fn camera(map: &SceneMap, request: &RefineRequest, width: u32, height: u32) -> Result<Option<Intrinsics>, RefineError> {
    if let Some([fx, fy, cx, cy]) = request.intrinsics {
        let k = Intrinsics { width, height, fx, fy, cx, cy };
        k.validate()?;
        return Ok(Some(k));
    }
    let m = &map.intrinsics;
    if (m.width, m.height) == (width, height) {
        return Ok(Some(*m));
    }
    // Same aspect ratio to within a pixel of the longer side: the same camera resized.
    let same_shape = (u64::from(width) * u64::from(m.height)).abs_diff(u64::from(height) * u64::from(m.width))
        <= u64::from(m.width.max(m.height));
    Ok(same_shape.then(|| m.scaled_to(width, height)))
}

fn frame_features(
    map: &SceneMap,
    image: &[u8],
    request: &RefineRequest,
    limits: &ImageLimits,
) -> Result<FrameFeatures, RefineError> {
    let started = Instant::now();
    // The regressed path decodes this image too (and its bytes are still reserved): it
    // is readable and within the limits, or that decode answers the error.
    let rgb = decode_rgb(image, limits, JpegScaling::Exact).map_err(|e| RefineError::Failed(e.to_string()))?;
    let (width, height) = (rgb.width as u32, rgb.height as u32);
    let camera = camera(map, request, width, height)?;
    let (features, sketch) = match camera {
        Some(_) => {
            let grey = GreyImage::from_rgb(width, height, &rgb.pixels);
            let sketch = map.view_grid().and_then(|grid| Sketch::from_rgb(width, height, &rgb.pixels, grid));
            drop(rgb);
            let features = features::extract(&grey, &map.features).map_err(|e| RefineError::Failed(e.to_string()))?;
            (Some(features), sketch)
        }
        None => (None, None),
    };
    let elapsed_ms = started.elapsed().as_secs_f64() * 1e3;
    Ok(FrameFeatures { camera, width, height, features, sketch, elapsed_ms })
}

#[cfg(test)]
mod tests {
    use super::*;
    use effloc_geometry::features::FeatureParams;

    /// A map of no frames: the camera is all these tests read of it.
    fn small_map() -> SceneMap {
        let intrinsics = Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };
        SceneMap { scene: "room".into(), intrinsics, features: FeatureParams::default(), frames: vec![] }
    }

    #[test]
    fn the_camera_is_the_request_s_or_the_map_s_resized_never_another_shape() {
        let map = small_map();
        let none = RefineRequest::default();
        assert_eq!(camera(&map, &none, 640, 480).unwrap(), Some(map.intrinsics));
        let half = camera(&map, &none, 320, 240).unwrap().unwrap();
        assert_eq!((half.fx, half.cx), (262.5, 159.5));
        assert_eq!(camera(&map, &none, 640, 640).unwrap(), None, "another shape: camera unknown");
        let own = RefineRequest { intrinsics: Some([500.0, 500.0, 320.0, 320.0]), ..none };
        assert_eq!(camera(&map, &own, 640, 640).unwrap().unwrap().fx, 500.0);
        let outside = RefineRequest { intrinsics: Some([500.0, 500.0, 900.0, 320.0]), ..none };
        assert!(camera(&map, &outside, 640, 640).unwrap_err().to_string().contains("cx = 900"));
    }

    #[test]
    fn matching_spreads_only_for_a_request_alone_in_the_pipeline() {
        assert_eq!(matching_threads(2, 1), 2, "one client: the idle core helps");
        assert_eq!(matching_threads(2, 0), 2, "nobody counted: as alone");
        assert_eq!(matching_threads(2, 2), 1, "another request has work for the cores");
        assert_eq!(matching_threads(16, 40), 1);
        assert_eq!(matching_threads(1, 1), 1, "switched off");
        assert_eq!(matching_threads(0, 1), 1);
    }

    #[test]
    fn intrinsics_from_a_query_are_four_positive_numbers() {
        assert_eq!(RefineRequest::parse_intrinsics("525,525,319.5,239.5").unwrap(), [525.0, 525.0, 319.5, 239.5]);
        assert!(RefineRequest::parse_intrinsics("525,525,319.5").is_err());
        assert!(RefineRequest::parse_intrinsics("-525,525,319.5,239.5").is_err());
    }
}
