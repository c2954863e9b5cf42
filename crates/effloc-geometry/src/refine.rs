//! One frame's refinement: the mapped frames near the regressed pose (and those the
//! network's descriptor found), the query's features matched with theirs, PnP over
//! the 2D-3D pairs, and the policy that accepts the refined pose or keeps the
//! regressed one, saying why.

use std::time::Instant;

use serde::Serialize;

use super::camera::Intrinsics;
use super::features::Features;
use super::map::SceneMap;
use super::matching::{self, MatchParams};
use super::pnp::{self, PnpParams, Solved, Uncertainty};
use super::rotation;
use super::support;
use super::view::{self, Sketch};

/// Every setting of the refinement, with the defaults measured on the shipped room.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineParams {
    /// Mapped frames nearest the regressed pose that are matched (and, in the second
    /// pass, nearest the first pass's pose).
    pub frames_by_pose: usize,
    /// Their optical axes must lie within this angle of the pose's ...
    pub max_view_angle_deg: f64,
    /// ... and they are ranked by distance plus a metre per this many degrees.
    pub deg_per_m: f64,
    /// How the query's descriptors are matched to the frames'.
    pub matching: MatchParams,
    /// The robust PnP's settings.
    pub pnp: PnpParams,
    /// Fewest PnP inliers of an accepted pose (in both passes).
    pub min_inliers: usize,
    /// Smallest share of the last pass's matches that are inliers: a frame of
    /// elsewhere that shares one picture with the scene finds a consistent pose on
    /// that picture alone, among many matches that fit nothing.
    pub min_inlier_ratio: f64,
    /// Largest relative difference between the focal length the inliers ask for and
    /// the camera's: a camera whose focal length is off is otherwise refined to a pose
    /// moved along its axis (10 % off: ~0.36 m on the shipped room), as well supported.
    pub max_focal_error: f64,
    /// A pose whose inliers lie on one plane (this share of them within
    /// `plane_tolerance_m` of it) must have them cover at least `min_planar_coverage`
    /// of the image (an 8 x 6 grid's cells; 0: no check): a frame of elsewhere that
    /// sees a picture this scene also hangs finds a consistent pose on that flat
    /// patch alone, where a view of the scene's own wall sees the wall around it.
    pub planar_share: f64,
    /// How near a plane an inlier lies to be on it, metres.
    pub plane_tolerance_m: f64,
    /// The image share a planar pose's inliers must cover.
    pub min_planar_coverage: f64,
    /// Where the map carries its frames' coarse views: the least agreement
    /// ([`view::agreement`], the best of the `views_compared` mapped views nearest the
    /// pose) a pose whose inliers lie on one plane must show between the query's image
    /// and the scene around the picture (0: no check). A picture that also hangs
    /// elsewhere brings its own wall, floor and furniture with it.
    pub min_view_agreement: f64,
    /// How many of the nearest mapped views the query is compared with.
    pub views_compared: usize,
    /// Where the frames near the regressed pose give no pose (a network misled by the
    /// image's exposure, say), the first pass runs again on this many mapped frames whose
    /// views look most like the query (0: never; maps without views: never).
    pub frames_by_look: usize,
    /// Where the network's `in_scene` must hold for a pose to be refined.
    pub require_in_scene: InSceneGate,
    /// The second pass, from the frames around the first pass's pose, must land within
    /// this of the first: a wrong place that matched one repeated picture does not
    /// find the rest of the scene around it.
    pub max_disagreement_m: f64,
    /// The same in degrees.
    pub max_disagreement_deg: f64,
    /// Farthest an accepted pose may lie from the regressed one.
    pub max_shift_m: f64,
    /// The most it may turn from it, degrees.
    pub max_turn_deg: f64,
    /// Threads a pass's matching may use, its frames split between them (1: the
    /// calling thread alone). The poses do not depend on it; the service raises it for
    /// a request that has the machine to itself.
    pub matching_threads: usize,
}

/// Where the network's judgement of a frame (`in_scene`) gates its refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InSceneGate {
    /// Every refined pose needs it: a frame the network judges out of scene is not
    /// refined (and costs no refinement work).
    Always,
    /// Only a pose whose inliers lie on one plane (`planar_share`) needs it: one plane
    /// does not tell a place from another that hangs the same picture, where inliers in
    /// depth do. A weak scene index then costs the geometry only its flat views.
    Planar,
    /// Never: the geometry's checks alone decide.
    Never,
}

impl InSceneGate {
    /// Whether a frame the network judged so (`None`: a model without a scene index)
    /// is refused before any matching: nothing the geometry finds would change it.
    pub fn refuses_unmatched(self, in_scene: Option<bool>) -> bool {
        self == InSceneGate::Always && in_scene == Some(false)
    }

    /// Whether a pose, its inliers on one plane or not, is refused for the network's
    /// judgement of its frame.
    pub fn refuses(self, in_scene: Option<bool>, planar: bool) -> bool {
        in_scene == Some(false)
            && match self {
                InSceneGate::Always => true,
                InSceneGate::Planar => planar,
                InSceneGate::Never => false,
            }
    }
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams {
            frames_by_pose: 5,
            max_view_angle_deg: 45.0,
            deg_per_m: 15.0,
            matching: MatchParams::default(),
            pnp: PnpParams::default(),
            min_inliers: 30,
            // The shipped room's refined held-out frames: all at 0.44 or more (1 % under
            // 0.52); frames of another room (seed 7) that reached PnP: all at 0.22 or
            // less. Halfway.
            min_inlier_ratio: 0.33,
            // The shipped room's validation walk, the right camera: within 3.4 % (5-95 %:
            // 0.7 %); the camera 10 % off: 8-10 %.
            max_focal_error: 0.05,
            // The shipped room's refined test and validation frames (273): 52 with
            // planar inliers, covering 27 % of the image or more; the frames of rooms
            // seed 7 and 9 refined on its map with the network's gate off (19): 17
            // planar, all covering 25 % or less.
            planar_share: 0.95,
            plane_tolerance_m: 0.02,
            min_planar_coverage: 0.26,
            // The network's gate off (`Never`), on the shipped room's test walks and on
            // room-seed47's (tiny prior): right poses with planar inliers agree at 0.92 or
            // more on the shipped room, 0.68 and 0.84 for the lowest two of room-seed47's
            // 61 (the rest 0.856 or more); the images of rooms 41 and 43 refined on one of
            // their pictures before the check at 0.75 or less (the shipped map's 4: 0.75,
            // 0.48, 0.48, -0.01; room-seed47's 30 flat poses: 0.13 or less). Between the
            // highest of them and the second-lowest right pose.
            min_view_agreement: 0.80,
            views_compared: 2,
            // The shipped room's test walks with their images' gamma changed (0.6, 1.6):
            // the network puts them 1.6 m / 80 deg off (median), and the frames near its
            // poses refined 30 and 37 %; with the 5 frames that look most like each image
            // as well, 87.5 and 75.5 %, none more than 11 cm off. As they are, the shipped
            // room and the untuned rooms 55 and 57 refined the same or 1 % more, and none
            // of 405 images of elsewhere (models/RESULTS.md, "An image the network
            // misplaces").
            frames_by_look: 5,
            // Rooms of other structures (seeds 41 and 43) and five photos as negatives, on
            // the shipped room and four rooms with tiny priors (seeds 21-31): `Always`
            // refines 60-98 % of the held-out frames (the tiny priors' index judges up to
            // 71 of 200 out of scene), `Never` 91-100 % but 4 of 405 negatives on the
            // shipped map (every one on one picture), `Planar` 90.5-100 % and those 4 not.
            // With the view check those flat poses are refused by the geometry itself:
            // `Never` then refined 93.5 % (shipped room) and 95.5 % (room-seed47) with 0
            // of 405 negatives each, `Planar` 93.0 and 91.5 % with 0 as well.
            require_in_scene: InSceneGate::Never,
            max_disagreement_m: 0.25,
            max_disagreement_deg: 5.0,
            // The shipped room's regressed poses: 98.5 % within 3 m and all within 4,
            // but 11 of 200 turned more than 60 degrees (opposite walls look alike to
            // the network) while their refined poses were right: the bound is on
            // position only.
            max_shift_m: 4.0,
            max_turn_deg: 180.0,
            matching_threads: 1,
        }
    }
}

/// Why the regressed pose was kept.
/// Why the regressed pose was kept (the answer's `reason`, with its numbers).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum Rejection {
    /// The map has no frame near the regressed pose.
    NoNearbyFrames,
    /// Too few 2D-3D matches for a pose.
    FewMatches {
        /// Matches found.
        matches: usize,
    },
    /// PnP found no pose.
    NoPose {
        /// The solver's words.
        detail: String,
    },
    /// A pose, with too little support.
    FewInliers {
        /// Inliers found.
        inliers: usize,
        /// Inliers needed.
        min_inliers: usize,
    },
    /// Enough inliers, but among many more matches that fit no pose.
    LowInlierRatio {
        /// Inliers found.
        inliers: usize,
        /// Matches they were found among.
        matches: usize,
        /// The share needed.
        min_ratio: f64,
    },
    /// The inliers ask for another focal length than the camera's (the map's, or the
    /// request's `intrinsics`): the pose would be moved along the optical axis.
    FocalMismatch {
        /// The focal length the inliers ask for, over the camera's.
        focal_ratio: f64,
        /// The largest relative difference allowed.
        max_error: f64,
    },
    /// The inliers lie on one plane, in a small part of the image: a flat picture
    /// seen from elsewhere fits as well.
    Planar {
        /// The inliers' share on one plane.
        plane_share: f64,
        /// The image share they cover.
        coverage: f64,
        /// The coverage needed.
        min_coverage: f64,
    },
    /// The inliers lie on one plane, and the rest of the image does not show the scene
    /// around it: the same picture hanging elsewhere.
    ViewMismatch {
        /// The agreement of the query's image with the mapped views, seen from the pose.
        agreement: f64,
        /// The agreement needed.
        min_agreement: f64,
    },
    /// The frames around the pose found do not confirm it.
    Unconfirmed {
        /// How far the second pass landed from the first, metres.
        disagreement_m: f64,
        /// And turned from it, degrees.
        disagreement_deg: f64,
    },
    /// A well-supported pose too far from the regressed one: the repeated pictures
    /// of a scene can make a wrong place match.
    FarFromRegressed {
        /// Its distance from the regressed pose, metres.
        shift_m: f64,
        /// Its turn from it, degrees.
        turn_deg: f64,
    },
    /// The network judged the frame not of the scene (its confidence's `in_scene`): a
    /// picture that hangs in this scene and in another matches as well in both.
    OutOfScene,
    /// The image has another shape than the map's camera and the request gave no
    /// intrinsics of its own: its camera is unknown.
    UnknownCamera {
        /// The image's width.
        width: u32,
        /// Its height.
        height: u32,
    },
}

impl Rejection {
    /// Its machine-readable name, as the answers and the metrics spell it.
    pub fn label(&self) -> &'static str {
        match self {
            Rejection::NoNearbyFrames => "no_nearby_frames",
            Rejection::FewMatches { .. } => "few_matches",
            Rejection::NoPose { .. } => "no_pose",
            Rejection::FewInliers { .. } => "few_inliers",
            Rejection::LowInlierRatio { .. } => "low_inlier_ratio",
            Rejection::FocalMismatch { .. } => "focal_mismatch",
            Rejection::Planar { .. } => "planar",
            Rejection::ViewMismatch { .. } => "view_mismatch",
            Rejection::Unconfirmed { .. } => "unconfirmed",
            Rejection::FarFromRegressed { .. } => "far_from_regressed",
            Rejection::OutOfScene => "out_of_scene",
            Rejection::UnknownCamera { .. } => "unknown_camera",
        }
    }
}

/// Refined or not.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "pose_source", rename_all = "snake_case")]
pub enum Outcome {
    /// The geometry's pose answers.
    Refined {
        /// Camera centre, metres.
        position: [f64; 3],
        /// Camera-to-world rotation, w first.
        orientation: [f64; 4],
    },
    /// The network's pose answers, for this reason.
    Regressed(Rejection),
}

/// What the refinement did for one frame, for the answer and the logs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Refinement {
    /// Refined, or why not.
    #[serde(flatten)]
    pub outcome: Outcome,
    /// 2D-3D matches and PnP inliers of the last pass that ran.
    pub matches: usize,
    /// Of them, the inliers.
    pub inliers: usize,
    /// RMS reprojection error of the inliers, pixels (absent without a pose).
    pub reprojection_error_px: Option<f64>,
    /// One standard deviation of the last pass's pose, from its inliers.
    pub uncertainty: Option<Uncertainty>,
    /// The focal length the last pass's inliers ask for, over the camera's.
    pub focal_ratio: Option<f64>,
    /// The largest share of the last pass's inliers on one plane.
    pub plane_share: Option<f64>,
    /// The share of an 8 x 6 grid over the image whose cells hold an inlier.
    pub coverage: Option<f64>,
    /// How well the query's image shows the mapped views nearest the last pass's pose
    /// (absent where the map has no views, or none overlaps).
    pub view_agreement: Option<f64>,
    /// How far the confirming pass landed from the first (both ran).
    #[serde(skip)]
    pub disagreement: Option<(f64, f64)>,
    /// The mapped frames matched in the last pass.
    pub frames: Vec<String>,
    /// The pose PnP found, accepted or not (for evaluation and the logs).
    #[serde(skip)]
    pub candidate: Option<([f64; 3], [f64; 4])>,
    /// Matching's share of the time.
    pub matching_ms: f64,
    /// PnP's share of the time.
    pub pnp_ms: f64,
    /// The most threads one pass's matching used (up to `RefineParams::matching_threads`;
    /// 0: nothing was matched).
    pub matching_threads: usize,
    /// The whole stage for this frame (decode, features, matching, PnP), milliseconds;
    /// set by whoever timed it.
    pub elapsed_ms: f64,
}

impl Refinement {
    /// The regressed pose kept before any matching (nothing was spent on it).
    pub fn kept(why: Rejection) -> Refinement {
        Refinement {
            outcome: Outcome::Regressed(why),
            matches: 0,
            inliers: 0,
            reprojection_error_px: None,
            uncertainty: None,
            focal_ratio: None,
            plane_share: None,
            coverage: None,
            view_agreement: None,
            disagreement: None,
            frames: Vec::new(),
            candidate: None,
            matching_ms: 0.0,
            pnp_ms: 0.0,
            matching_threads: 0,
            elapsed_ms: 0.0,
        }
    }
}

/// What a solved pass offers the policy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evidence {
    /// PnP inliers.
    pub inliers: usize,
    /// Matches they were found among.
    pub matches: usize,
    /// The focal length the inliers ask for, over the camera's.
    pub focal_ratio: Option<f64>,
    /// The inliers' largest share on one plane.
    pub plane_share: Option<f64>,
    /// The image share they cover.
    pub coverage: Option<f64>,
    /// The query's agreement with the mapped views around the pose.
    pub view_agreement: Option<f64>,
}

/// The acceptance policy, a pure function of the evidence. `in_scene`: the network's
/// judgement of the frame, where the model has a scene index.
pub fn decide(
    params: &RefineParams,
    evidence: Evidence,
    shift_m: f64,
    turn_deg: f64,
    in_scene: Option<bool>,
) -> Result<(), Rejection> {
    let Evidence { inliers, matches, focal_ratio, plane_share, coverage, view_agreement } = evidence;
    if params.require_in_scene.refuses_unmatched(in_scene) {
        return Err(Rejection::OutOfScene);
    }
    if inliers < params.min_inliers {
        return Err(Rejection::FewInliers { inliers, min_inliers: params.min_inliers });
    }
    if (inliers as f64) < params.min_inlier_ratio * matches as f64 {
        return Err(Rejection::LowInlierRatio { inliers, matches, min_ratio: params.min_inlier_ratio });
    }
    if let Some(ratio) = focal_ratio.filter(|r| (r - 1.0).abs() > params.max_focal_error) {
        return Err(Rejection::FocalMismatch { focal_ratio: ratio, max_error: params.max_focal_error });
    }
    if let (Some(plane_share), Some(coverage)) = (plane_share, coverage) {
        if plane_share >= params.planar_share && coverage < params.min_planar_coverage {
            return Err(Rejection::Planar { plane_share, coverage, min_coverage: params.min_planar_coverage });
        }
    }
    let planar = plane_share.is_some_and(|share| share >= params.planar_share);
    if let Some(agreement) = view_agreement.filter(|a| planar && *a < params.min_view_agreement) {
        return Err(Rejection::ViewMismatch { agreement, min_agreement: params.min_view_agreement });
    }
    if params.require_in_scene.refuses(in_scene, planar) {
        return Err(Rejection::OutOfScene);
    }
    if shift_m > params.max_shift_m || turn_deg > params.max_turn_deg {
        return Err(Rejection::FarFromRegressed { shift_m, turn_deg });
    }
    Ok(())
}

/// The frames to match: `extra` (say, the descriptor's nearest training frames) first,
/// then the nearest by pose, without repeats.
pub fn candidate_frames(
    map: &SceneMap,
    position: [f64; 3],
    orientation: [f64; 4],
    extra: &[usize],
    params: &RefineParams,
) -> Vec<usize> {
    let mut frames: Vec<usize> = extra.iter().copied().filter(|&i| i < map.frames.len()).collect();
    for i in
        map.nearest_by_pose(position, orientation, params.frames_by_pose, params.max_view_angle_deg, params.deg_per_m)
    {
        if !frames.contains(&i) {
            frames.push(i);
        }
    }
    frames
}

/// One pass: match against `frames`, solve.
struct Pass {
    frames: Vec<usize>,
    matches: usize,
    solved: Result<Solved, Rejection>,
    /// The largest share of the solved pose's inliers on one plane.
    plane_share: Option<f64>,
    /// The share of the image's grid cells that hold an inlier.
    coverage: Option<f64>,
}

/// RANSAC samples of the plane test: a plane holding half the inliers is drawn with
/// probability 1/8 per sample, so 64 samples miss it once in ~5,000.
const PLANE_ITERATIONS: usize = 64;

/// What the passes spent: time in matching and in PnP, and the most threads one
/// pass's matching used.
#[derive(Debug, Clone, Copy, Default)]
struct Spent {
    matching_ms: f64,
    pnp_ms: f64,
    matching_threads: usize,
}

/// Each frame's matches with the query, computed once for both passes.
type MatchCache = Vec<(usize, Vec<(usize, usize)>)>;

/// Matches the query with each of `frames` not in `cache` yet, on up to
/// `params.matching_threads` threads, each a contiguous run of the frames; the cache
/// gets them in the frames' order, so nothing after depends on the split. Returns the
/// threads it used, one per run (0: every frame was matched already).
fn match_new_frames(
    map: &SceneMap,
    features: &Features,
    frames: &[usize],
    params: &RefineParams,
    cache: &mut MatchCache,
) -> usize {
    let new: Vec<usize> = frames.iter().copied().filter(|f| !cache.iter().any(|(g, _)| g == f)).collect();
    let match_run = |run: &[usize]| -> MatchCache {
        run.iter()
            .map(|&f| {
                (f, matching::match_descriptors(&features.descriptors, &map.frames[f].descriptors, &params.matching))
            })
            .collect()
    };
    if new.is_empty() {
        return 0;
    }
    // One thread: one run, matched here, no helper spawned. Runs of equal length can
    // need fewer threads than asked (5 frames on 4: runs of 2, 2 and 1).
    let run_length = new.len().div_ceil(params.matching_threads.clamp(1, new.len()));
    let threads_used = new.len().div_ceil(run_length);
    std::thread::scope(|scope| {
        let mut runs = new.chunks(run_length);
        let here = runs.next().unwrap_or_default();
        let helpers: Vec<_> = runs.map(|run| scope.spawn(move || match_run(run))).collect();
        cache.extend(match_run(here));
        for helper in helpers {
            // A helper's panic is this thread's, as if it had matched those frames itself.
            cache.extend(helper.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)));
        }
    });
    threads_used
}

fn pass(
    map: &SceneMap,
    features: &Features,
    k: &Intrinsics,
    frames: Vec<usize>,
    params: &RefineParams,
    spent: &mut Spent,
    cache: &mut MatchCache,
) -> Pass {
    let started = Instant::now();
    spent.matching_threads = spent.matching_threads.max(match_new_frames(map, features, &frames, params, cache));
    let mut points = Vec::new();
    let mut pixels = Vec::new();
    for &f in &frames {
        let frame = &map.frames[f];
        let (_, found) = cache.iter().find(|(g, _)| *g == f).expect("every frame of the pass is matched");
        for &(q, m) in found {
            points.push(frame.points[m]);
            pixels.push(features.keypoints[q]);
        }
    }
    spent.matching_ms += started.elapsed().as_secs_f64() * 1e3;
    let matches = points.len();
    let solved = if frames.is_empty() {
        Err(Rejection::NoNearbyFrames)
    } else if matches < params.min_inliers.max(4) {
        Err(Rejection::FewMatches { matches })
    } else {
        let started = Instant::now();
        let solved = pnp::solve(&points, &pixels, k, &params.pnp);
        spent.pnp_ms += started.elapsed().as_secs_f64() * 1e3;
        solved.map_err(|e| Rejection::NoPose { detail: e.to_string() })
    };
    let plane_share = solved.as_ref().ok().and_then(|s| {
        let inlying: Vec<[f32; 3]> = s.inliers.iter().map(|&i| points[i]).collect();
        support::best_plane_share(&inlying, params.plane_tolerance_m, PLANE_ITERATIONS)
    });
    let coverage = solved.as_ref().ok().map(|s| {
        let inlying: Vec<[f32; 2]> = s.inliers.iter().map(|&i| pixels[i]).collect();
        support::image_coverage(&inlying, k.width, k.height, 8, 6)
    });
    Pass { frames, matches, solved, plane_share, coverage }
}

/// Refines the regressed pose (`position`, camera-to-world `orientation`) of a query
/// with `features`, seen by camera `k`: a first pass from the frames near the
/// regressed pose (and `extra`), a second from the frames near the first pass's pose,
/// which confirms it and, from closer viewpoints, sharpens it. `in_scene` is the
/// network's judgement of the frame (`None` without a scene index); `sketch`, the
/// query's coarse view on the map's grid, where the map carries views.
#[allow(clippy::too_many_arguments)]
pub fn refine(
    map: &SceneMap,
    features: &Features,
    sketch: Option<&Sketch>,
    k: &Intrinsics,
    position: [f64; 3],
    orientation: [f64; 4],
    extra: &[usize],
    in_scene: Option<bool>,
    params: &RefineParams,
) -> Refinement {
    if params.require_in_scene.refuses_unmatched(in_scene) {
        // Refused whatever the geometry says (`decide`): spend nothing on it.
        return Refinement::kept(Rejection::OutOfScene);
    }
    let (mut spent, mut cache) = (Spent::default(), MatchCache::new());
    let frames = candidate_frames(map, position, orientation, extra, params);
    let mut first = pass(map, features, k, frames, params, &mut spent, &mut cache);
    let found_nothing = |p: &Pass| p.solved.as_ref().map_or(true, |s| s.inliers.len() < params.min_inliers);
    let mut by_look = false;
    if let Some(sketch) = sketch.filter(|_| params.frames_by_look > 0 && found_nothing(&first)) {
        // The scene's own retrieval: the frames that look like the query, wherever the
        // network put it (the second pass and every check but the shift bound still apply).
        let alike: Vec<usize> =
            map.most_alike(sketch, params.frames_by_look).into_iter().filter(|f| !first.frames.contains(f)).collect();
        if !alike.is_empty() {
            first = pass(map, features, k, alike, params, &mut spent, &mut cache);
            by_look = true;
        }
    }
    let done = |p: &Pass, outcome: Outcome, spent: Spent| {
        let solved = p.solved.as_ref().ok();
        Refinement {
            outcome,
            matches: p.matches,
            inliers: solved.map_or(0, |s| s.inliers.len()),
            reprojection_error_px: solved.map(|s| s.rmse_px),
            uncertainty: solved.and_then(|s| s.uncertainty),
            focal_ratio: solved.and_then(|s| s.focal_ratio),
            plane_share: p.plane_share,
            coverage: p.coverage,
            view_agreement: None,
            disagreement: None,
            frames: p.frames.iter().map(|&f| map.frames[f].name.clone()).collect(),
            candidate: solved.map(|s| (s.position, s.orientation)),
            matching_ms: spent.matching_ms,
            pnp_ms: spent.pnp_ms,
            matching_threads: spent.matching_threads,
            elapsed_ms: spent.matching_ms + spent.pnp_ms,
        }
    };
    let found = match &first.solved {
        Err(why) => return done(&first, Outcome::Regressed(why.clone()), spent),
        Ok(s) if s.inliers.len() < params.min_inliers => {
            let why = Rejection::FewInliers { inliers: s.inliers.len(), min_inliers: params.min_inliers };
            return done(&first, Outcome::Regressed(why), spent);
        }
        Ok(s) => s.clone(),
    };
    let around = map.nearest_by_pose(
        found.position,
        found.orientation,
        params.frames_by_pose,
        params.max_view_angle_deg,
        params.deg_per_m,
    );
    let second = pass(map, features, k, around, params, &mut spent, &mut cache);
    let confirmed = match &second.solved {
        Err(why) => return done(&second, Outcome::Regressed(why.clone()), spent),
        Ok(s) => s.clone(),
    };
    let disagreement_m = distance(confirmed.position, found.position);
    let disagreement_deg = rotation::angle_deg(confirmed.orientation, found.orientation);
    if disagreement_m > params.max_disagreement_m || disagreement_deg > params.max_disagreement_deg {
        let why = Rejection::Unconfirmed { disagreement_m, disagreement_deg };
        return Refinement {
            disagreement: Some((disagreement_m, disagreement_deg)),
            ..done(&second, Outcome::Regressed(why), spent)
        };
    }
    let shift_m = distance(confirmed.position, position);
    let turn_deg = rotation::angle_deg(confirmed.orientation, orientation);
    let view_agreement =
        sketch.and_then(|s| view_agreement(map, s, k, confirmed.position, confirmed.orientation, params));
    let evidence = Evidence {
        inliers: confirmed.inliers.len(),
        matches: second.matches,
        focal_ratio: confirmed.focal_ratio,
        plane_share: second.plane_share,
        coverage: second.coverage,
        view_agreement,
    };
    // A pose found from the frames that look like the image is not held to the
    // network's: the network's pose already gave nothing, and on images it misplaced
    // (the shipped room's walks with their gamma changed) every such pose the bound
    // refused was right, while no image of elsewhere reached it.
    let policy =
        if by_look { RefineParams { max_shift_m: f64::INFINITY, max_turn_deg: 180.0, ..*params } } else { *params };
    let outcome = match decide(&policy, evidence, shift_m, turn_deg, in_scene) {
        Ok(()) => Outcome::Refined { position: confirmed.position, orientation: confirmed.orientation },
        Err(why) => Outcome::Regressed(why),
    };
    Refinement {
        disagreement: Some((disagreement_m, disagreement_deg)),
        view_agreement,
        ..done(&second, outcome, spent)
    }
}

/// The best agreement of the query's sketch, seen from the pose, with the mapped views
/// nearest it (`None`: no view near, or none overlaps the query).
fn view_agreement(
    map: &SceneMap,
    sketch: &Sketch,
    k: &Intrinsics,
    position: [f64; 3],
    orientation: [f64; 4],
    params: &RefineParams,
) -> Option<f64> {
    let near =
        map.nearest_views(position, orientation, params.views_compared, params.max_view_angle_deg, params.deg_per_m);
    near.into_iter()
        .filter_map(|f| {
            let frame = &map.frames[f];
            let v = frame.view.as_ref()?;
            view::agreement(
                v,
                &map.intrinsics,
                frame.position.map(f64::from),
                frame.orientation.map(f64::from),
                sketch,
                k,
                position,
                orientation,
            )
        })
        .reduce(f64::max)
}

/// Euclidean distance between two points.
pub fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A seeded pseudo-random sequence (xorshift): the same test data on every run.
    fn xorshift(mut state: u64) -> impl FnMut() -> u64 {
        move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        }
    }

    /// A random 256-bit ORB descriptor from `random`.
    fn random_descriptor(random: &mut impl FnMut() -> u64) -> [u8; 32] {
        let mut d = [0u8; 32];
        for chunk in d.chunks_mut(8) {
            chunk.copy_from_slice(&random().to_le_bytes());
        }
        d
    }

    fn ev(inliers: usize, matches: usize, focal_ratio: Option<f64>) -> Evidence {
        Evidence { inliers, matches, focal_ratio, plane_share: None, coverage: None, view_agreement: None }
    }

    #[test]
    fn the_policy_needs_support_and_a_pose_near_the_regressed_one() {
        let p = RefineParams::default();
        assert_eq!(decide(&p, ev(200, 300, Some(1.01)), 0.5, 10.0, None), Ok(()));
        assert_eq!(decide(&p, ev(200, 300, None), 0.5, 170.0, Some(true)), Ok(()), "no bound on the turn by default");
        assert_eq!(
            decide(&p, ev(29, 40, None), 0.5, 10.0, None),
            Err(Rejection::FewInliers { inliers: 29, min_inliers: 30 })
        );
        assert_eq!(
            decide(&p, ev(40, 190, None), 0.5, 10.0, None),
            Err(Rejection::LowInlierRatio { inliers: 40, matches: 190, min_ratio: 0.33 }),
            "a picture shared with elsewhere: 40 consistent matches among 190"
        );
        assert_eq!(
            decide(&p, ev(900, 1000, Some(1.09)), 0.1, 1.0, None),
            Err(Rejection::FocalMismatch { focal_ratio: 1.09, max_error: 0.05 }),
            "a camera whose focal length is 9 % off"
        );
        assert_eq!(
            decide(&p, ev(200, 300, None), 4.5, 10.0, None),
            Err(Rejection::FarFromRegressed { shift_m: 4.5, turn_deg: 10.0 })
        );
        let bounded = RefineParams { max_turn_deg: 60.0, ..p };
        assert_eq!(
            decide(&bounded, ev(200, 300, None), 0.5, 61.0, None),
            Err(Rejection::FarFromRegressed { shift_m: 0.5, turn_deg: 61.0 })
        );
        let always = RefineParams { require_in_scene: InSceneGate::Always, ..p };
        assert_eq!(decide(&always, ev(900, 1000, None), 0.1, 1.0, Some(false)), Err(Rejection::OutOfScene));
        let geometry_alone = RefineParams { require_in_scene: InSceneGate::Never, ..p };
        assert_eq!(decide(&geometry_alone, ev(900, 1000, None), 0.1, 1.0, Some(false)), Ok(()));
        // `Planar` asks the network only about a pose whose inliers lie on one plane.
        let planar = RefineParams { require_in_scene: InSceneGate::Planar, ..p };
        let in_depth = Evidence { plane_share: Some(0.6), coverage: Some(0.5), ..ev(900, 1000, None) };
        let flat = Evidence { plane_share: Some(0.97), ..in_depth };
        assert_eq!(decide(&planar, in_depth, 0.1, 1.0, Some(false)), Ok(()), "inliers in depth: the geometry decides");
        assert_eq!(
            decide(&planar, flat, 0.1, 1.0, Some(false)),
            Err(Rejection::OutOfScene),
            "one plane: the network too"
        );
        assert_eq!(decide(&planar, flat, 0.1, 1.0, Some(true)), Ok(()));
        assert_eq!(decide(&planar, flat, 0.1, 1.0, None), Ok(()), "a model without a scene index");
        // The default asks the geometry alone: a flat pose with its surroundings.
        assert_eq!(p.require_in_scene, InSceneGate::Never);
        assert_eq!(decide(&p, flat, 0.1, 1.0, Some(false)), Ok(()), "no view to compare: as before the check");
        assert_eq!(decide(&geometry_alone, flat, 0.1, 1.0, Some(false)), Ok(()));
        let picture = Evidence { plane_share: Some(1.0), coverage: Some(0.19), ..ev(200, 300, None) };
        assert_eq!(
            decide(&p, picture, 0.5, 10.0, None),
            Err(Rejection::Planar { plane_share: 1.0, coverage: 0.19, min_coverage: 0.26 }),
            "every inlier on one picture, in a fifth of the image"
        );
        let wall = Evidence { coverage: Some(0.4), ..picture };
        assert_eq!(decide(&p, wall, 0.5, 10.0, None), Ok(()), "a wall seen across the image");
        let corner = Evidence { plane_share: Some(0.6), ..picture };
        assert_eq!(decide(&p, corner, 0.5, 10.0, None), Ok(()), "an object in one corner of the image, not flat");
        let unchecked = RefineParams { min_planar_coverage: 0.0, ..p };
        assert_eq!(decide(&unchecked, picture, 0.5, 10.0, None), Ok(()));
        // A flat pose whose surroundings are not the scene's, whatever the network says.
        let poster = Evidence { view_agreement: Some(0.48), ..flat };
        assert_eq!(
            decide(&p, poster, 0.1, 1.0, Some(true)),
            Err(Rejection::ViewMismatch { agreement: 0.48, min_agreement: 0.80 }),
            "the same picture hanging in another room"
        );
        assert_eq!(decide(&p, Evidence { view_agreement: Some(0.93), ..poster }, 0.1, 1.0, Some(false)), Ok(()));
        assert_eq!(
            decide(&planar, Evidence { view_agreement: Some(0.93), ..poster }, 0.1, 1.0, Some(false)),
            Err(Rejection::OutOfScene),
            "`Planar`: the network's judgement as well"
        );
        assert_eq!(decide(&p, Evidence { view_agreement: Some(0.48), ..in_depth }, 0.1, 1.0, None), Ok(()), "in depth");
        let no_views = RefineParams { min_view_agreement: 0.0, ..p };
        assert_eq!(decide(&no_views, poster, 0.1, 1.0, Some(true)), Ok(()), "the check off");
    }

    #[test]
    fn matching_split_between_threads_finds_what_one_thread_finds() {
        // Seven frames of random descriptors; the query holds noisy copies of some of each.
        let mut random = xorshift(0x2545_f491_4f6c_dd1d);
        let mut map = crate::map::tests::small_map();
        use crate::map::MapFrame;
        map.frames = (0..7)
            .map(|i| {
                let descriptors: Vec<[u8; 32]> = (0..60).map(|_| random_descriptor(&mut random)).collect();
                let points = (0..60).map(|j| [i as f32, j as f32, 4.0]).collect();
                MapFrame { name: format!("f{i}"), descriptors, points, ..map.frames[0].clone() }
            })
            .collect();
        let mut query = Features { keypoints: Vec::new(), descriptors: Vec::new() };
        for frame in &map.frames {
            for d in frame.descriptors.iter().step_by(3) {
                let mut noisy = *d;
                noisy[(random() % 32) as usize] ^= 1 << (random() % 8);
                query.descriptors.push(noisy);
                query.keypoints.push([query.keypoints.len() as f32, 0.0]);
            }
        }
        let one_thread = |frames: &[usize], cache: &mut MatchCache| {
            assert_eq!(match_new_frames(&map, &query, frames, &RefineParams::default(), cache), 1);
        };
        let mut expected = MatchCache::new();
        one_thread(&[4, 0, 3, 6, 2, 1, 5], &mut expected);
        assert!(expected.iter().all(|(_, pairs)| pairs.len() >= 15), "the noisy copies match");
        // Five new frames: on 4 threads, runs of 2, 2 and 1 (three threads).
        for (threads, runs) in [(2, 2), (3, 3), (4, 3), (8, 5)] {
            let params = RefineParams { matching_threads: threads, ..RefineParams::default() };
            // The first pass matched frames 4 and 0: the second matches the others only.
            let mut cache = MatchCache::new();
            one_thread(&[4, 0], &mut cache);
            let used = match_new_frames(&map, &query, &[3, 4, 0, 6, 2, 1, 5], &params, &mut cache);
            assert_eq!(cache, expected, "{threads} threads");
            assert_eq!(used, runs, "five frames were new, {threads} threads");
            assert_eq!(match_new_frames(&map, &query, &[5, 3], &params, &mut cache), 0, "nothing new");
        }
    }

    #[test]
    fn frames_that_look_like_the_image_find_the_pose_a_misled_prior_cannot() {
        use crate::map::MapFrame;
        use crate::view::{FrameView, ViewGrid};
        let mut random = xorshift(0x9e37_79b9_7f4a_7c15);
        let mut map = crate::map::tests::small_map();
        let k = map.intrinsics;
        let grid = ViewGrid { columns: 4, rows: 3 };
        let view = |f: fn(u8) -> u8| FrameView {
            sketch: Sketch { grid, rgb: (0..36u8).map(|i| f(i * 7)).collect() },
            depth_mm: vec![3000; 12],
        };
        // Where the camera is: at the origin, looking along +z at points on four depths.
        let (mut points, mut pixels) = (Vec::new(), Vec::new());
        for i in 0..120 {
            let (u, v) = (20.0 + (i * 37 % 600) as f64, 20.0 + (i * 53 % 440) as f64);
            points.push(k.back_project(u, v, 2.0 + (i % 4) as f64 * 0.8).map(|c| c as f32));
            pixels.push([u as f32, v as f32]);
        }
        let descriptors: Vec<[u8; 32]> = (0..120).map(|_| random_descriptor(&mut random)).collect();
        let ahead = [1.0f32, 0.0, 0.0, 0.0];
        let there = MapFrame {
            name: "there".into(),
            position: [0.0; 3],
            orientation: ahead,
            descriptors: descriptors.clone(),
            points: points.clone(),
            view: Some(view(|v| v)),
        };
        // Where a misled network puts it, 2 m away: six frames that saw none of it.
        map.frames = (0..6)
            .map(|i| MapFrame {
                name: format!("misled{i}"),
                position: [2.0 + 0.1 * i as f32, 0.0, 0.0],
                orientation: ahead,
                descriptors: (0..120).map(|_| random_descriptor(&mut random)).collect(),
                points: points.clone(),
                view: Some(view(|v| 255 - v)),
            })
            .chain([there])
            .collect();
        let query = Features { keypoints: pixels, descriptors };
        // The query's sketch: the view of `there`, darker (what misled the network).
        let sketch = Sketch { grid, rgb: (0..36u8).map(|i| i * 7 / 2 + 20).collect() };
        let regressed = ([2.2, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]);
        let run = |sketch: Option<&Sketch>, frames_by_look: usize| {
            let params = RefineParams { frames_by_look, ..RefineParams::default() };
            refine(&map, &query, sketch, &k, regressed.0, regressed.1, &[], None, &params)
        };
        let near_the_prior = run(Some(&sketch), 0);
        assert!(matches!(near_the_prior.outcome, Outcome::Regressed(_)), "{:?}", near_the_prior.outcome);
        assert!(!near_the_prior.frames.contains(&"there".to_string()));
        let by_look = run(Some(&sketch), 5);
        match by_look.outcome {
            Outcome::Refined { position, .. } => assert!(distance(position, [0.0; 3]) < 1e-3, "{position:?}"),
            other => panic!("{other:?}"),
        }
        assert!(by_look.frames.contains(&"there".to_string()), "{:?}", by_look.frames);
        assert_eq!(by_look.inliers, 120);
        // A map without views (no sketch) falls back on nothing.
        assert!(matches!(run(None, 5).outcome, Outcome::Regressed(_)));
        // The network's pose beyond --refine-max-shift-m: the pose the look found is not
        // held to it.
        let near_only = RefineParams { max_shift_m: 1.0, ..RefineParams::default() };
        let found = refine(&map, &query, Some(&sketch), &k, regressed.0, regressed.1, &[], None, &near_only);
        assert!(matches!(found.outcome, Outcome::Refined { .. }), "{:?}", found.outcome);
    }

    #[test]
    fn candidates_put_the_extra_frames_first_without_repeats() {
        let map = crate::map::tests::small_map();
        let ahead = [1.0, 0.0, 0.0, 0.0];
        let params = RefineParams { frames_by_pose: 2, ..RefineParams::default() };
        assert_eq!(candidate_frames(&map, [0.9, 0.0, 1.5], ahead, &[0, 7], &params), vec![0, 1]);
        assert_eq!(candidate_frames(&map, [0.9, 0.0, 1.5], ahead, &[2], &params), vec![2, 1, 0]);
    }
}
