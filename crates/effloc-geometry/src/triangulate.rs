//! Building a scene map from frames with known poses and no depth, as hloc
//! triangulates from known poses: each frame's ORB keypoints are matched with those of
//! its nearest frames by pose, and each match is triangulated from the two known
//! cameras. A match is kept only where the two rays meet in front of both cameras, at
//! an angle wide enough to fix the depth, and reproject within a pixel or two in both
//! images: the known poses' epipolar geometry is what rejects the wrong matches that
//! the descriptor's ratio test lets through. Depth, where a layout has it, gives more
//! points for less work ([`super::build`]); this is the way in for every layout that
//! records poses only (7-Scenes without rendered depth, Cambridge, a COLMAP model).

use super::camera::Intrinsics;
use super::features::Features;
use super::map::MapFrame;
use super::matching::{match_descriptors, MatchParams};
use super::refine::distance;
use super::rotation::{self, Matrix};

/// The triangulation's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriangulationParams {
    /// Frames each frame is matched with (the nearest by position whose optical axis
    /// lies within `max_view_angle_deg`).
    pub neighbours: usize,
    /// The largest angle between two matched frames' optical axes.
    pub max_view_angle_deg: f64,
    /// Closer frames give too short a baseline for depth: skipped.
    pub min_baseline_m: f64,
    /// Smallest angle between the two rays of a kept point.
    pub min_ray_angle_deg: f64,
    /// Largest reprojection error of a kept point, in both images.
    pub max_reprojection_px: f64,
    /// How two frames' descriptors are matched.
    pub matching: MatchParams,
}

impl Default for TriangulationParams {
    fn default() -> Self {
        // Chosen on the shipped room's validation walk (models/RESULTS.md): the nearest
        // frames of a walk are a few centimetres apart, too short a baseline to fix a
        // depth; 10 frames at least 0.4 m away with 6 degrees between the rays gave 84 %
        // refined at 0.7 cm, against 68 % at 2.4 cm for 3 frames, 5 cm, 1.5 degrees.
        TriangulationParams {
            neighbours: 10,
            max_view_angle_deg: 45.0,
            min_baseline_m: 0.4,
            min_ray_angle_deg: 6.0,
            max_reprojection_px: 2.0,
            matching: MatchParams::default(),
        }
    }
}

/// One frame with its pose and its features.
#[derive(Debug, Clone)]
pub struct PosedFeatures {
    /// Its name in the scene index.
    pub name: String,
    /// Camera centre and camera-to-world rotation (w-first).
    pub position: [f64; 3],
    /// Camera-to-world rotation, w-first unit quaternion.
    pub orientation: [f64; 4],
    /// Its keypoints and descriptors.
    pub features: Features,
}

/// A camera as the triangulation uses it: centre and camera-to-world rotation.
struct Camera {
    centre: [f64; 3],
    to_world: Matrix,
}

impl Camera {
    fn of(view: &PosedFeatures) -> Camera {
        Camera { centre: view.position, to_world: rotation::matrix_from_quaternion(view.orientation) }
    }

    /// The world direction of the ray through pixel (u, v).
    fn ray(&self, k: &Intrinsics, pixel: [f32; 2]) -> [f64; 3] {
        let d = rotation::apply(&self.to_world, k.back_project(f64::from(pixel[0]), f64::from(pixel[1]), 1.0));
        normalised(d)
    }

    /// The pixel of a world point, `None` behind the camera.
    fn project(&self, k: &Intrinsics, p: [f64; 3]) -> Option<[f64; 2]> {
        let rel = [p[0] - self.centre[0], p[1] - self.centre[1], p[2] - self.centre[2]];
        k.project(rotation::apply(&rotation::transpose(&self.to_world), rel))
    }

    fn axis(&self) -> [f64; 3] {
        [self.to_world[0][2], self.to_world[1][2], self.to_world[2][2]]
    }
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalised(v: [f64; 3]) -> [f64; 3] {
    let n = dot(v, v).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

/// The point two rays (centre, unit direction) come closest at (the midpoint of their
/// common perpendicular), when it lies in front of both and the rays are not parallel.
fn midpoint(c1: [f64; 3], d1: [f64; 3], c2: [f64; 3], d2: [f64; 3]) -> Option<[f64; 3]> {
    let w = [c1[0] - c2[0], c1[1] - c2[1], c1[2] - c2[2]];
    let (b, d, e) = (dot(d1, d2), dot(d1, w), dot(d2, w));
    let denominator = 1.0 - b * b;
    if denominator < 1e-12 {
        return None;
    }
    let s = (b * e - d) / denominator;
    let t = (e - b * d) / denominator;
    if s <= 0.0 || t <= 0.0 {
        return None;
    }
    Some(std::array::from_fn(|i| 0.5 * (c1[i] + s * d1[i] + c2[i] + t * d2[i])))
}

fn reprojection(camera: &Camera, k: &Intrinsics, p: [f64; 3], pixel: [f32; 2]) -> f64 {
    match camera.project(k, p) {
        Some(q) => (q[0] - f64::from(pixel[0])).hypot(q[1] - f64::from(pixel[1])),
        None => f64::INFINITY,
    }
}

/// The frames `at` is matched with: the nearest by position, at least the minimum
/// baseline away, looking within the view angle of its axis.
fn neighbours(views: &[PosedFeatures], cameras: &[Camera], at: usize, params: &TriangulationParams) -> Vec<usize> {
    let cos_max = params.max_view_angle_deg.to_radians().cos();
    let mut near: Vec<(f64, usize)> = (0..views.len())
        .filter(|&j| j != at)
        .map(|j| (distance(cameras[at].centre, cameras[j].centre), j))
        .filter(|&(d, j)| d >= params.min_baseline_m && dot(cameras[at].axis(), cameras[j].axis()) >= cos_max)
        .collect();
    near.sort_by(|a, b| a.0.total_cmp(&b.0));
    near.into_iter().take(params.neighbours).map(|(_, j)| j).collect()
}

/// The map of `views`: for each frame, its keypoints that triangulated with a
/// neighbour's, each with its scene point (the widest-angle one where several did).
pub fn triangulate(views: &[PosedFeatures], k: &Intrinsics, params: &TriangulationParams) -> Vec<MapFrame> {
    let cameras: Vec<Camera> = views.iter().map(Camera::of).collect();
    let min_cos = params.min_ray_angle_deg.to_radians().cos();
    (0..views.len())
        .map(|i| {
            let (view, camera) = (&views[i], &cameras[i]);
            // Per keypoint: the best point found so far, by the cosine of its ray angle.
            let mut best: Vec<Option<(f64, [f64; 3])>> = vec![None; view.features.len()];
            for j in neighbours(views, &cameras, i, params) {
                let other = &views[j].features;
                for (a, b) in match_descriptors(&view.features.descriptors, &other.descriptors, &params.matching) {
                    let (pa, pb) = (view.features.keypoints[a], other.keypoints[b]);
                    let (ra, rb) = (camera.ray(k, pa), cameras[j].ray(k, pb));
                    let cos = dot(ra, rb);
                    if cos > min_cos {
                        continue;
                    }
                    let Some(p) = midpoint(camera.centre, ra, cameras[j].centre, rb) else { continue };
                    let fits = reprojection(camera, k, p, pa) <= params.max_reprojection_px
                        && reprojection(&cameras[j], k, p, pb) <= params.max_reprojection_px;
                    if fits && best[a].is_none_or(|(c, _)| cos < c) {
                        best[a] = Some((cos, p));
                    }
                }
            }
            let mut descriptors = Vec::new();
            let mut points = Vec::new();
            for (a, found) in best.iter().enumerate() {
                if let Some((_, p)) = found {
                    descriptors.push(view.features.descriptors[a]);
                    points.push(p.map(|v| v as f32));
                }
            }
            MapFrame {
                name: view.name.clone(),
                position: view.position.map(|v| v as f32),
                orientation: view.orientation.map(|v| v as f32),
                descriptors,
                points,
                view: None,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Views 0.3 m apart at 3-4 m: short baselines, so looser bounds than the default's.
    fn params() -> TriangulationParams {
        TriangulationParams {
            neighbours: 3,
            min_baseline_m: 0.05,
            min_ray_angle_deg: 1.5,
            ..TriangulationParams::default()
        }
    }

    const K: Intrinsics = Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };

    /// A descriptor of its own for each scene point (far apart in Hamming distance).
    fn descriptor(i: usize) -> [u8; 32] {
        let mut state = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        std::array::from_fn(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state as u8
        })
    }

    /// Views along x, all looking down +z (camera-to-world identity), of points on a
    /// wall 3-4 m away; each view sees every point it can, with its descriptor.
    fn views(points: &[[f64; 3]], centres: &[[f64; 3]]) -> Vec<PosedFeatures> {
        centres
            .iter()
            .enumerate()
            .map(|(v, &c)| {
                let camera = Camera { centre: c, to_world: rotation::matrix_from_quaternion([1.0, 0.0, 0.0, 0.0]) };
                let mut features = Features::default();
                for (i, p) in points.iter().enumerate() {
                    if let Some(px) =
                        camera.project(&K, *p).filter(|q| q[0] >= 0.0 && q[0] < 640.0 && q[1] >= 0.0 && q[1] < 480.0)
                    {
                        features.keypoints.push([px[0] as f32, px[1] as f32]);
                        features.descriptors.push(descriptor(i));
                    }
                }
                PosedFeatures { name: format!("v{v}"), position: c, orientation: [1.0, 0.0, 0.0, 0.0], features }
            })
            .collect()
    }

    fn wall() -> Vec<[f64; 3]> {
        (0..200)
            .map(|i| [-1.5 + (i % 20) as f64 * 0.15, -1.0 + (i / 20) as f64 * 0.2, 3.0 + (i % 7) as f64 * 0.15])
            .collect()
    }

    #[test]
    fn known_poses_recover_the_scene_points_to_a_millimetre() {
        let points = wall();
        let frames = triangulate(&views(&points, &[[0.0; 3], [0.3, 0.0, 0.0], [0.6, 0.0, 0.0]]), &K, &params());
        let mapped: usize = frames.iter().map(|f| f.points.len()).sum();
        assert!(mapped > 400, "{mapped} points mapped of 3 x {}", points.len());
        for frame in &frames {
            for (d, p) in frame.descriptors.iter().zip(&frame.points) {
                let truth = points[(0..points.len()).find(|&i| descriptor(i) == *d).unwrap()];
                let error = distance(truth, p.map(f64::from));
                assert!(error < 2e-3, "{}: {p:?} vs {truth:?}", frame.name);
            }
        }
    }

    #[test]
    fn matches_the_known_poses_contradict_are_dropped() {
        let points = wall();
        let mut seen = views(&points, &[[0.0; 3], [0.3, 0.0, 0.0]]);
        // The second view's keypoints shuffled: every descriptor match is a wrong one.
        seen[1].features.keypoints.rotate_left(7);
        let frames = triangulate(&seen, &K, &params());
        let mapped: usize = frames.iter().map(|f| f.points.len()).sum();
        assert!(mapped < 10, "{mapped} wrong matches triangulated");
    }

    #[test]
    fn frames_too_close_or_looking_elsewhere_are_not_neighbours() {
        let points = wall();
        let mut seen = views(&points, &[[0.0; 3], [0.01, 0.0, 0.0], [0.3, 0.0, 0.0], [0.6, 0.0, 0.0]]);
        // The last one turned 90 degrees about y: it looks along x.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        seen[3].orientation = [h, 0.0, h, 0.0];
        let cameras: Vec<Camera> = seen.iter().map(Camera::of).collect();
        assert_eq!(neighbours(&seen, &cameras, 0, &params()), vec![2]);
    }
}
