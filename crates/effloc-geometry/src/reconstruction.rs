//! The 3D points a structure-from-motion reconstruction records with its poses
//! (COLMAP's `points3D.txt` with each image's 2D observations, Cambridge's `.nvm`), and
//! the check that the poses, the camera and the layout's conventions agree with them.
//!
//! Their descriptors are SIFT's and the map's are ORB's, so the map does not reuse the
//! points (it triangulates its own from the same poses, as hloc does); what the points
//! give is proof that the poses and the camera are read right: every observation must
//! reproject, under its image's pose and the map's camera, where the reconstruction saw
//! it. A camera read from the wrong line, a focal length of a resized image, a pose
//! inverted or a principal point off by half the image shows as tens of pixels here,
//! at build time and naming the file, instead of as a map that never refines.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::build::View;
use super::camera::Intrinsics;
use super::rotation;
use super::sevenscenes::DatasetError;

/// A frame's median reprojection error above this refuses the build: SfM models
/// reproject within 1-2 px; every convention error measured gives tens.
pub const MAX_MEDIAN_REPROJECTION_PX: f64 = 4.0;

/// One 2D observation of a reconstruction's point (pixel centres at integers).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Where in the image.
    pub pixel: [f64; 2],
    /// Which point, by the reconstruction's id.
    pub point: u64,
}

/// The points of a reconstruction and where each view (by its map name) saw them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Reconstruction {
    /// The file the points came from, for errors.
    pub source: PathBuf,
    /// Each point's scene coordinates, by id.
    pub points: HashMap<u64, [f64; 3]>,
    /// Each view's observations, by its map name.
    pub observations: HashMap<String, Vec<Observation>>,
}

/// What the check measured, for the build's report.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ReconstructionCheck {
    /// The file checked.
    pub source: PathBuf,
    /// Its points.
    pub points: usize,
    /// Observations in the mapped views.
    pub observations: usize,
    /// Views whose observations were reprojected.
    pub views_checked: usize,
    /// Median reprojection error of the observations through the recorded poses, pixels.
    pub median_px: f64,
    /// Its 90th percentile.
    pub p90_px: f64,
}

/// Where `point` (world) falls in the view's image, `None` behind it.
fn reproject(view: &View, k: &Intrinsics, point: [f64; 3]) -> Option<[f64; 2]> {
    let to_camera = rotation::transpose(&rotation::matrix_from_quaternion(view.orientation));
    let d = [point[0] - view.position[0], point[1] - view.position[1], point[2] - view.position[2]];
    k.project(rotation::apply(&to_camera, d))
}

fn median_of(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Checks every observation of the mapped `views` against their poses and `k`. A view
/// whose observations reproject more than `max_median_px` off (median), or behind
/// it, is an error naming the reconstruction's file and the view.
pub fn check(
    reconstruction: &Reconstruction,
    views: &[View],
    k: &Intrinsics,
    max_median_px: f64,
) -> Result<ReconstructionCheck, DatasetError> {
    let file_error = |problem: String| DatasetError::File { path: reconstruction.source.clone(), problem };
    let mut all = Vec::new();
    let mut views_checked = 0;
    for view in views {
        let Some(seen) = reconstruction.observations.get(&view.name).filter(|s| !s.is_empty()) else {
            continue;
        };
        let mut errors = Vec::with_capacity(seen.len());
        for observation in seen {
            let point = reconstruction.points.get(&observation.point).ok_or_else(|| {
                file_error(format!(
                    "{} observes point {}, which the reconstruction lacks",
                    view.name, observation.point
                ))
            })?;
            errors.push(
                reproject(view, k, *point)
                    .map_or(f64::INFINITY, |uv| (uv[0] - observation.pixel[0]).hypot(uv[1] - observation.pixel[1])),
            );
        }
        let median = median_of(&mut errors);
        if median.is_nan() || median > max_median_px {
            let behind = errors.iter().filter(|e| e.is_infinite()).count();
            return Err(file_error(format!(
                "{}: its {} observed points reproject {} from where the reconstruction saw them ({behind} behind \
                 the camera), under its pose and the camera fx={:.1} fy={:.1} cx={:.1} cy={:.1}: the pose, the \
                 camera or the layout's convention is wrong (at most {max_median_px} px)",
                view.name,
                errors.len(),
                if median.is_finite() { format!("{median:.1} px (median)") } else { "behind the camera".into() },
                k.fx,
                k.fy,
                k.cx,
                k.cy,
            )));
        }
        views_checked += 1;
        all.extend(errors);
    }
    let observations = all.len();
    let (median_px, p90_px) = if all.is_empty() {
        (f64::NAN, f64::NAN)
    } else {
        let median = median_of(&mut all);
        (median, all[(all.len() * 9 / 10).min(all.len() - 1)])
    };
    Ok(ReconstructionCheck {
        source: reconstruction.source.clone(),
        points: reconstruction.points.len(),
        observations,
        views_checked,
        median_px,
        p90_px,
    })
}

/// Reads the whole of a reconstruction's text file (names it on failure).
pub(super) fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|e| DatasetError::File { path: path.to_path_buf(), problem: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics { width: 640, height: 480, fx: 500.0, fy: 500.0, cx: 319.5, cy: 239.5 };

    fn view(name: &str, x: f64) -> View {
        View {
            name: name.into(),
            colour: PathBuf::new(),
            depth: PathBuf::new(),
            position: [x, 0.0, 0.0],
            orientation: [1.0, 0.0, 0.0, 0.0],
        }
    }

    /// Points on a plane 4 m ahead, seen by two cameras 0.5 m apart, observed exactly
    /// where `k` puts them.
    fn scene(k: &Intrinsics) -> (Reconstruction, Vec<View>) {
        let views = vec![view("a.png", 0.0), view("b.png", 0.5)];
        let mut reconstruction = Reconstruction { source: "model/points3D.txt".into(), ..Default::default() };
        for i in 0..20u64 {
            let p = [(i % 5) as f64 * 0.4 - 0.8, (i / 5) as f64 * 0.4 - 0.6, 4.0];
            reconstruction.points.insert(i, p);
            for v in &views {
                let pixel = reproject(v, k, p).unwrap();
                reconstruction.observations.entry(v.name.clone()).or_default().push(Observation { pixel, point: i });
            }
        }
        (reconstruction, views)
    }

    #[test]
    fn a_consistent_reconstruction_passes_and_reports_what_it_checked() {
        let (reconstruction, views) = scene(&K);
        let report = check(&reconstruction, &views, &K, MAX_MEDIAN_REPROJECTION_PX).unwrap();
        assert_eq!((report.points, report.observations, report.views_checked), (20, 40, 2));
        assert!(report.median_px < 1e-9 && report.p90_px < 1e-9, "{report:?}");
    }

    #[test]
    fn a_wrong_camera_or_pose_is_refused_naming_the_file_and_the_view() {
        let (reconstruction, views) = scene(&K);
        // A focal length 20 % off (the camera of a resized image).
        let wrong = Intrinsics { fx: 600.0, fy: 600.0, ..K };
        let error = check(&reconstruction, &views, &wrong, MAX_MEDIAN_REPROJECTION_PX).unwrap_err().to_string();
        assert!(error.contains("points3D.txt") && error.contains("a.png") && error.contains("px (median)"), "{error}");
        // A pose turned half round: every point behind the camera.
        let mut turned = views.clone();
        turned[1].orientation = [0.0, 0.0, 1.0, 0.0];
        let error = check(&reconstruction, &turned, &K, MAX_MEDIAN_REPROJECTION_PX).unwrap_err().to_string();
        assert!(error.contains("b.png") && error.contains("20 behind"), "{error}");
        // An observation of a point the file does not have.
        let mut broken = reconstruction.clone();
        broken.points.remove(&3);
        let error = check(&broken, &views, &K, MAX_MEDIAN_REPROJECTION_PX).unwrap_err().to_string();
        assert!(error.contains("point 3"), "{error}");
    }
}
