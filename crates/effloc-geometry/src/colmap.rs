//! A COLMAP text model, as `effloc.data.colmap` reads it for training: what users run
//! on their own images. `ROOT/images/NAME`, `ROOT/sparse/0/images.txt` (or
//! `sparse/images.txt`, `images.txt`) with `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`
//! (world-to-camera: the centre is -Rᵀt) then a line of 2D points, `cameras.txt` beside
//! it, and `ROOT/train.txt` / `test.txt` / `val.txt` listing image names or sequence
//! folders. Frames are named `images/NAME`, as the model's scene index names them.
//! COLMAP's points (`points3D.txt`, and each image's 2D observations of them) carry SIFT
//! descriptors, not the map's: they check the poses and the camera
//! ([`super::reconstruction`]), and the map triangulates its own ORB points from the
//! same poses (`--geometry triangulate`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::build::{RecordedSplit, View};
use super::camera::Intrinsics;
use super::reconstruction::{self, Observation, Reconstruction};
use super::rotation;
use super::sevenscenes::DatasetError;

const MODEL_CANDIDATES: [&str; 3] = ["sparse/0", "sparse", "."];

fn error(path: &Path, problem: impl std::fmt::Display) -> DatasetError {
    DatasetError::File { path: path.to_path_buf(), problem: problem.to_string() }
}

/// The folder of the text model under `root`, when it has one.
pub fn model_folder(root: &Path) -> Option<PathBuf> {
    MODEL_CANDIDATES.iter().map(|c| root.join(c)).find(|dir| dir.join("images.txt").is_file())
}

/// One image of the model: its camera, pose and observations of the model's points.
struct Posed {
    camera: u32,
    position: [f64; 3],
    orientation: [f64; 4],
    observations: Vec<Observation>,
}

/// An image's `POINTS2D[] as (X, Y, POINT3D_ID)` line: the observed points (id -1:
/// not triangulated), moved to pixel centres at integers.
fn read_observations(line: &str) -> Option<Vec<Observation>> {
    let fields: Vec<&str> = line.split_whitespace().collect();
    if !fields.len().is_multiple_of(3) {
        return None;
    }
    let mut observations = Vec::new();
    for triple in fields.chunks_exact(3) {
        let (x, y) = (triple[0].parse::<f64>().ok()?, triple[1].parse::<f64>().ok()?);
        let id = triple[2].parse::<i64>().ok()?;
        if let Ok(point) = u64::try_from(id) {
            observations.push(Observation { pixel: [x - 0.5, y - 0.5], point });
        }
    }
    Some(observations)
}

/// `points3D.txt`: `POINT3D_ID X Y Z R G B ERROR TRACK[]` (empty: poses only).
fn read_points(path: &Path) -> Result<std::collections::HashMap<u64, [f64; 3]>, DatasetError> {
    let text = reconstruction::read_text(path)?;
    let mut points = std::collections::HashMap::new();
    for (number, line) in text.lines().enumerate().filter(|(_, l)| !l.starts_with('#') && !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split_whitespace().collect();
        let parsed = (fields.len() >= 8).then(|| {
            let xyz: Option<Vec<f64>> =
                fields[1..4].iter().map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite())).collect();
            Some((fields[0].parse::<u64>().ok()?, xyz?))
        });
        let Some(Some((id, xyz))) = parsed else {
            return Err(error(
                path,
                format!("line {}: expected `POINT3D_ID X Y Z R G B ERROR TRACK[]`, got {:?}", number + 1, line.trim()),
            ));
        };
        points.insert(id, [xyz[0], xyz[1], xyz[2]]);
    }
    Ok(points)
}

fn read_images(path: &Path) -> Result<BTreeMap<String, Posed>, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| error(path, e))?;
    // Comment lines go; the rest alternate pose line / points line (possibly empty).
    let lines: Vec<(usize, &str)> = text.lines().enumerate().filter(|(_, l)| !l.starts_with('#')).collect();
    let mut images = BTreeMap::new();
    for pair in lines.chunks(2) {
        let (number, line) = pair[0];
        if line.trim().is_empty() {
            continue;
        }
        let at = |problem: String| error(path, format!("line {}: {problem}", number + 1));
        let observations = match pair.get(1) {
            None => Vec::new(),
            Some((points_number, points)) => read_observations(points)
                .ok_or_else(|| error(path, format!("line {}: expected `X Y POINT3D_ID` triples", points_number + 1)))?,
        };
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.len() < 10 {
            return Err(at(format!("expected `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, got {:?}", line.trim())));
        }
        let values: Vec<f64> = fields[1..8]
            .iter()
            .map(|v| v.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| at(format!("the pose is not 7 numbers: {:?}", line.trim())))?;
        let q = [values[0], values[1], values[2], values[3]];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if values.iter().any(|v| !v.is_finite()) || (norm - 1.0).abs() > 1e-3 {
            return Err(at(format!("the quaternion is not a finite unit quaternion (|q| = {norm:.6})")));
        }
        let camera = fields[8].parse::<u32>().map_err(|_| at(format!("camera id {:?} is not a number", fields[8])))?;
        let world_to_camera = rotation::matrix_from_quaternion(q.map(|v| v / norm));
        let to_world = rotation::transpose(&world_to_camera);
        let t = rotation::apply(&to_world, [values[4], values[5], values[6]]);
        let name = fields[9..].join(" "); // COLMAP names may contain spaces
        images.insert(
            name,
            Posed {
                camera,
                position: [-t[0], -t[1], -t[2]],
                orientation: rotation::quaternion_from_matrix(&to_world),
                observations,
            },
        );
    }
    if images.is_empty() {
        return Err(error(path, "no images in the COLMAP model"));
    }
    Ok(images)
}

/// The pinhole camera of `cameras.txt`'s line for `id`. COLMAP puts pixel centres at
/// half-integers, this crate at integers: the principal point moves by half a pixel.
fn read_camera(path: &Path, id: u32) -> Result<Intrinsics, DatasetError> {
    let text = std::fs::read_to_string(path).map_err(|e| error(path, e))?;
    for (number, line) in text.lines().enumerate().filter(|(_, l)| !l.starts_with('#') && !l.trim().is_empty()) {
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.first().and_then(|f| f.parse::<u32>().ok()) != Some(id) {
            continue;
        }
        let at = |problem: String| error(path, format!("line {}: {problem}", number + 1));
        let numbers: Vec<f64> = fields
            .get(2..)
            .unwrap_or_default()
            .iter()
            .map(|v| v.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| at(format!("expected `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`, got {:?}", line.trim())))?;
        let model = fields.get(1).copied().unwrap_or_default();
        let (width, height) = match numbers.get(..2) {
            Some([w, h]) => (*w as u32, *h as u32),
            _ => return Err(at("no width and height".into())),
        };
        let params = &numbers[2..];
        let distorted = |k: &[f64]| k.iter().any(|v| v.abs() > 1e-9);
        let (fx, fy, cx, cy) = match (model, params) {
            ("PINHOLE", [fx, fy, cx, cy]) => (*fx, *fy, *cx, *cy),
            ("SIMPLE_PINHOLE", [f, cx, cy]) => (*f, *f, *cx, *cy),
            ("SIMPLE_RADIAL" | "RADIAL", [f, cx, cy, k @ ..]) if !distorted(k) => (*f, *f, *cx, *cy),
            ("OPENCV", [fx, fy, cx, cy, k @ ..]) if !distorted(k) => (*fx, *fy, *cx, *cy),
            _ => {
                return Err(at(format!(
                    "camera model {model} with {} parameters: refinement needs a pinhole camera without \
                     distortion (undistort the images first: colmap image_undistorter writes a PINHOLE model)",
                    params.len()
                )))
            }
        };
        let k = Intrinsics { width, height, fx, fy, cx: cx - 0.5, cy: cy - 0.5 };
        k.validate().map_err(|e| at(e.to_string()))?;
        return Ok(k);
    }
    Err(error(path, format!("no camera {id}")))
}

/// The frames of `split` (train, test or val) under `root`, their camera (the model's
/// one camera: a map holds one) and, `with_points` and where `points3D.txt` lists any,
/// the model's points (a file that can be hundreds of MB: evaluation leaves it).
pub fn read_split(root: &Path, split: &str, with_points: bool) -> Result<RecordedSplit, DatasetError> {
    let model = model_folder(root).ok_or_else(|| {
        error(
            root,
            "no COLMAP text model (looked for sparse/0/images.txt, sparse/images.txt, images.txt; convert a \
             binary model with `colmap model_converter --output_type TXT`)",
        )
    })?;
    let images = read_images(&model.join("images.txt"))?;
    let list = root.join(format!("{split}.txt"));
    let text = std::fs::read_to_string(&list).map_err(|e| error(&list, e))?;
    let sequence_of = |name: &str| name.rsplit_once('/').map_or("", |(folder, _)| folder).to_string();
    let mut names = Vec::new();
    for (number, line) in text.lines().enumerate() {
        let entry = line.trim();
        if entry.is_empty() || entry.starts_with('#') {
            continue;
        }
        if images.contains_key(entry) {
            names.push(entry.to_string());
            continue;
        }
        let folder = entry.trim_end_matches('/');
        let in_folder: Vec<String> = images.keys().filter(|n| sequence_of(n) == folder).cloned().collect();
        if in_folder.is_empty() {
            return Err(error(
                &list,
                format!("line {}: {entry:?} is neither an image nor a sequence of the model", number + 1),
            ));
        }
        names.extend(in_folder);
    }
    if names.is_empty() {
        return Err(error(&list, format!("the {split} split lists no images")));
    }
    let camera = images[&names[0]].camera;
    if let Some(other) = names.iter().find(|n| images[*n].camera != camera) {
        return Err(error(
            &list,
            format!(
                "{other} has camera {} and {} camera {camera}: a map holds one camera",
                images[other].camera, names[0]
            ),
        ));
    }
    let k = read_camera(&model.join("cameras.txt"), camera)?;
    let points_file = model.join("points3D.txt");
    let points = if with_points && points_file.is_file() { read_points(&points_file)? } else { Default::default() };
    let mut found = Reconstruction { source: points_file, points, observations: Default::default() };
    let mut views = Vec::with_capacity(names.len());
    for name in names {
        let colour = root.join("images").join(&name);
        if !colour.is_file() {
            return Err(error(&colour, "the model lists this image but it does not exist"));
        }
        let posed = &images[&name];
        if !found.points.is_empty() {
            found.observations.insert(format!("images/{name}"), posed.observations.clone());
        }
        views.push(View {
            name: format!("images/{name}"),
            depth: colour.with_extension("depth.png"),
            colour,
            position: posed.position,
            orientation: posed.orientation,
        });
    }
    let reconstruction = (!found.points.is_empty()).then_some(found);
    Ok(RecordedSplit { views, camera: Some(k), reconstruction })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(dir: &Path, cameras: &str) {
        std::fs::create_dir_all(dir.join("sparse/0")).unwrap();
        std::fs::create_dir_all(dir.join("images/walk1")).unwrap();
        for name in ["walk1/a.png", "walk1/b.png"] {
            image::RgbImage::new(8, 6).save(dir.join("images").join(name)).unwrap();
        }
        // b: turned 90 degrees about y (world-to-camera), t = (0, 0, 1).
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let images =
            format!("# a comment\n1 1 0 0 0 0 0 0 1 walk1/a.png\n10 20 3\n2 {h} 0 {h} 0 0 0 1 1 walk1/b.png\n\n");
        std::fs::write(dir.join("sparse/0/images.txt"), images).unwrap();
        std::fs::write(dir.join("sparse/0/cameras.txt"), cameras).unwrap();
        std::fs::write(dir.join("train.txt"), "walk1\n").unwrap();
        std::fs::write(dir.join("test.txt"), "walk1/b.png\nwalk9\n").unwrap();
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("effloc-colmap-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn a_colmap_model_gives_named_views_their_centres_and_its_pinhole_camera() {
        let dir = scratch("ok");
        model(&dir, "1 PINHOLE 8 6 5.0 5.5 4.0 3.0\n");
        let split = read_split(&dir, "train", true).unwrap();
        let (views, k) = (split.views, split.camera.unwrap());
        assert_eq!(
            views.iter().map(|v| v.name.as_str()).collect::<Vec<_>>(),
            ["images/walk1/a.png", "images/walk1/b.png"]
        );
        assert_eq!(views[0].position, [0.0, 0.0, 0.0]);
        // x_cam = R x + t with t = (0, 0, 1): the centre is -Rᵀt = (1, 0, 0) for R a turn about y.
        let c = views[1].position;
        assert!((c[0] - 1.0).abs() < 1e-9 && c[1].abs() < 1e-9 && c[2].abs() < 1e-9, "{c:?}");
        assert_eq!((k.fx, k.fy, k.cx, k.cy, k.width), (5.0, 5.5, 3.5, 2.5, 8), "half a pixel moved");
        let error = read_split(&dir, "test", true).unwrap_err().to_string();
        assert!(error.contains("test.txt") && error.contains("\"walk9\""), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_models_points_come_with_their_observations_and_check_the_poses() {
        use crate::reconstruction::{check, MAX_MEDIAN_REPROJECTION_PX};
        let dir = scratch("points");
        model(&dir, "1 PINHOLE 8 6 5.0 5.5 4.0 3.0\n");
        // Point 3, seen by a (at the origin, looking down z) at COLMAP's (10, 20).
        std::fs::write(dir.join("sparse/0/points3D.txt"), "# header\n3 1.32 3.4 1.1 0 0 0 0.5 1 0\n").unwrap();
        let split = read_split(&dir, "train", true).unwrap();
        let reconstruction = split.reconstruction.expect("points3D.txt lists a point");
        assert_eq!(reconstruction.observations["images/walk1/a.png"], [Observation { pixel: [9.5, 19.5], point: 3 }]);
        let k = split.camera.unwrap();
        let report = check(&reconstruction, &split.views, &k, MAX_MEDIAN_REPROJECTION_PX).unwrap();
        assert!(report.observations == 1 && report.median_px < 1e-6, "{report:?}");
        std::fs::write(dir.join("sparse/0/points3D.txt"), "3 3.0 3.4 1.1 0 0 0 0.5 1 0\n").unwrap();
        let split = read_split(&dir, "train", true).unwrap();
        let error = check(split.reconstruction.as_ref().unwrap(), &split.views, &k, MAX_MEDIAN_REPROJECTION_PX)
            .unwrap_err()
            .to_string();
        assert!(error.contains("points3D.txt") && error.contains("walk1/a.png"), "{error}");
        std::fs::write(dir.join("sparse/0/points3D.txt"), "3 x 3.4 1.1\n").unwrap();
        let error = read_split(&dir, "train", true).unwrap_err().to_string();
        assert!(error.contains("points3D.txt") && error.contains("line 1"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_camera_with_distortion_is_refused_with_the_way_out() {
        let dir = scratch("distorted");
        model(&dir, "1 SIMPLE_RADIAL 8 6 5.0 4.0 3.0 0.08\n");
        let error = read_split(&dir, "train", true).unwrap_err().to_string();
        assert!(error.contains("cameras.txt") && error.contains("image_undistorter"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
        let dir = scratch("none");
        let error = read_split(&dir, "train", true).unwrap_err().to_string();
        assert!(error.contains("no COLMAP text model"), "{error}");
    }
}
