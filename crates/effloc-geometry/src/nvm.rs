//! VisualSFM's NVM_V3 reconstruction, as Cambridge Landmarks ships it
//! (`reconstruction.nvm`): a count of cameras, one line each
//! `NAME FOCAL QW QX QY QZ CX CY CZ RADIAL 0` (the world-to-camera rotation and the
//! camera centre, one focal length in pixels, the principal point at the image's
//! centre), then a count of points, one line each
//! `X Y Z R G B N (IMAGE_INDEX FEATURE_INDEX MX MY)*N` with the measurements relative
//! to the image's centre. A file may hold several models; the first is read.

use std::path::Path;

use super::camera::Intrinsics;
use super::reconstruction::{self, Observation, Reconstruction};
use super::rotation;
use super::sevenscenes::DatasetError;

/// Radial distortion that moves the image's corner more than this is refused: the
/// service's camera is a pinhole.
pub const MAX_CORNER_DISTORTION_PX: f64 = 2.0;

/// Per-image focal lengths further than this from their median are refused: a map
/// holds one camera, and refinement rejects a pose whose camera is 10 % off.
pub const MAX_FOCAL_SPREAD: f64 = 0.05;

/// One camera of the model.
#[derive(Debug, Clone, PartialEq)]
pub struct NvmCamera {
    /// The image's name with any leading `./`.
    pub name: String,
    /// Focal length, pixels.
    pub focal: f64,
    /// Camera centre and camera-to-world rotation (w-first).
    pub position: [f64; 3],
    /// Camera-to-world rotation, w-first unit quaternion.
    pub orientation: [f64; 4],
    /// Radial distortion coefficient (VisualSFM's one-parameter model).
    pub radial: f64,
}

/// One point: where it is and which cameras measured it where (relative to the centre).
#[derive(Debug, Clone, PartialEq)]
pub struct NvmPoint {
    /// Scene coordinates.
    pub position: [f64; 3],
    /// (camera index, pixel offset from the image centre) of each measurement.
    pub measurements: Vec<(usize, [f64; 2])>,
}

/// A VisualSFM reconstruction (Cambridge Landmarks' `reconstruction.nvm`).
#[derive(Debug, Clone, PartialEq)]
pub struct Nvm {
    /// Its cameras, in the file's order.
    pub cameras: Vec<NvmCamera>,
    /// Its points.
    pub points: Vec<NvmPoint>,
}

/// An image's name without its extension: Cambridge's model names `.jpg` the images
/// its dataset files list as `.png`.
pub fn stem(name: &str) -> &str {
    let name = name.trim_start_matches("./");
    name.rsplit_once('.').map_or(name, |(stem, _)| stem)
}

fn numbers(fields: &[&str]) -> Option<Vec<f64>> {
    fields.iter().map(|f| f.parse::<f64>().ok().filter(|v| v.is_finite())).collect()
}

/// Reads the first model of the NVM file at `path`.
pub fn read(path: &Path) -> Result<Nvm, DatasetError> {
    let text = reconstruction::read_text(path)?;
    let error = |line: usize, problem: String| DatasetError::File {
        path: path.to_path_buf(),
        problem: if line == 0 { problem } else { format!("line {line}: {problem}") },
    };
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).filter(|(_, l)| !l.is_empty());
    match lines.next() {
        Some((_, header)) if header.starts_with("NVM_V3") => {}
        _ => return Err(error(1, "not an NVM_V3 file (its first line is `NVM_V3`)".into())),
    }
    let mut count = |what: &str| -> Result<usize, DatasetError> {
        let (number, line) = lines.next().ok_or_else(|| error(0, format!("ends before the count of {what}")))?;
        line.parse::<usize>().map_err(|_| error(number, format!("expected the count of {what}, got {line:?}")))
    };
    let cameras_count = count("cameras")?;
    let mut cameras = Vec::with_capacity(cameras_count.min(1 << 16));
    for _ in 0..cameras_count {
        let (number, line) = lines.next().ok_or_else(|| error(0, "ends inside the camera list".into()))?;
        let fields: Vec<&str> = line.split_whitespace().collect();
        let values = (fields.len() >= 10).then(|| numbers(&fields[1..10])).flatten().ok_or_else(|| {
            error(number, format!("expected `NAME FOCAL QW QX QY QZ CX CY CZ RADIAL 0`, got {line:?}"))
        })?;
        let q = [values[1], values[2], values[3], values[4]];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > 1e-3 || values[0] <= 0.0 {
            return Err(error(number, format!("not a positive focal length and a unit quaternion: {line:?}")));
        }
        let world_to_camera = rotation::matrix_from_quaternion(q.map(|v| v / norm));
        cameras.push(NvmCamera {
            name: fields[0].trim_start_matches("./").to_string(),
            focal: values[0],
            position: [values[5], values[6], values[7]],
            orientation: rotation::quaternion_from_matrix(&rotation::transpose(&world_to_camera)),
            radial: values[8],
        });
    }
    // A model of cameras only (poses without points) ends here.
    let points_count = match lines.next() {
        None => 0,
        Some((number, line)) => {
            line.parse::<usize>().map_err(|_| error(number, format!("expected the count of points, got {line:?}")))?
        }
    };
    let mut points = Vec::with_capacity(points_count.min(1 << 20));
    for _ in 0..points_count {
        let (number, line) = lines.next().ok_or_else(|| error(0, "ends inside the point list".into()))?;
        let fields: Vec<&str> = line.split_whitespace().collect();
        let malformed = || {
            error(number, format!("expected `X Y Z R G B N` and N measurements `IMAGE FEATURE MX MY`, got {line:?}"))
        };
        let values = (fields.len() >= 7).then(|| numbers(&fields[..7])).flatten().ok_or_else(malformed)?;
        let n = fields[6].parse::<usize>().map_err(|_| malformed())?;
        if fields.len() != 7 + 4 * n {
            return Err(malformed());
        }
        let mut measurements = Vec::with_capacity(n);
        for m in fields[7..].chunks_exact(4) {
            let image = m[0].parse::<usize>().map_err(|_| malformed())?;
            if image >= cameras.len() {
                return Err(error(number, format!("measured in image {image} of {} cameras", cameras.len())));
            }
            let xy = numbers(&m[2..4]).ok_or_else(malformed)?;
            measurements.push((image, [xy[0], xy[1]]));
        }
        points.push(NvmPoint { position: [values[0], values[1], values[2]], measurements });
    }
    Ok(Nvm { cameras, points })
}

impl Nvm {
    /// The camera of the images `names` (by [`stem`]) of `width` x `height`: the median
    /// focal length, the principal point at the centre. Refused where their focal
    /// lengths differ by more than [`MAX_FOCAL_SPREAD`] or their distortion moves the
    /// corner more than [`MAX_CORNER_DISTORTION_PX`].
    pub fn camera_for(&self, path: &Path, names: &[&str], width: u32, height: u32) -> Result<Intrinsics, DatasetError> {
        let error = |problem: String| DatasetError::File { path: path.to_path_buf(), problem };
        let by_stem: std::collections::HashMap<&str, &NvmCamera> =
            self.cameras.iter().map(|c| (stem(&c.name), c)).collect();
        let mut focals = Vec::with_capacity(names.len());
        let mut radials = Vec::with_capacity(names.len());
        for name in names {
            let camera = by_stem.get(stem(name)).ok_or_else(|| error(format!("has no camera for {name}")))?;
            focals.push(camera.focal);
            radials.push(camera.radial);
        }
        if focals.is_empty() {
            return Err(error("no images to take the camera of".into()));
        }
        focals.sort_by(f64::total_cmp);
        radials.sort_by(f64::total_cmp);
        let focal = focals[focals.len() / 2];
        let spread = focals.iter().map(|f| (f / focal - 1.0).abs()).fold(0.0, f64::max);
        if spread > MAX_FOCAL_SPREAD {
            return Err(error(format!(
                "the images' focal lengths range {:.1}..{:.1} px ({:.1} % from their median): a map holds one camera; \
                 pass --intrinsics to choose one",
                focals[0],
                focals[focals.len() - 1],
                100.0 * spread
            )));
        }
        // The corner's distance from the centre, and how far distortion r moves it
        // (COLMAP's SIMPLE_RADIAL with k = -r on coordinates over the focal length).
        let corner = f64::from(width).hypot(f64::from(height)) / 2.0;
        let radial = radials[radials.len() / 2];
        let shift = radial.abs() * (corner / focal).powi(2) * corner;
        if shift > MAX_CORNER_DISTORTION_PX {
            return Err(error(format!(
                "the camera has radial distortion {radial} ({shift:.0} px at the image's corners): refinement needs a \
                 pinhole camera; undistort the images first (colmap image_undistorter), or pass --intrinsics to map \
                 them as they are"
            )));
        }
        let k = Intrinsics {
            width,
            height,
            fx: focal,
            fy: focal,
            cx: f64::from(width) / 2.0 - 0.5,
            cy: f64::from(height) / 2.0 - 0.5,
        };
        k.validate().map_err(|e| error(e.to_string()))?;
        Ok(k)
    }

    /// The points, observed in the images `names` (map names, matched by [`stem`]),
    /// in pixels with centres at integers for a camera of `k`'s size.
    pub fn reconstruction(&self, path: &Path, names: &[&str], k: &Intrinsics) -> Reconstruction {
        let index_of: std::collections::HashMap<&str, usize> =
            self.cameras.iter().enumerate().map(|(i, c)| (stem(&c.name), i)).collect();
        let name_of: std::collections::HashMap<usize, &str> =
            names.iter().filter_map(|n| index_of.get(stem(n)).map(|i| (*i, *n))).collect();
        let centre = [f64::from(k.width) / 2.0 - 0.5, f64::from(k.height) / 2.0 - 0.5];
        let mut reconstruction = Reconstruction { source: path.to_path_buf(), ..Default::default() };
        for (id, point) in self.points.iter().enumerate() {
            reconstruction.points.insert(id as u64, point.position);
            for (image, xy) in &point.measurements {
                if let Some(name) = name_of.get(image) {
                    let pixel = [xy[0] + centre[0], xy[1] + centre[1]];
                    let seen = reconstruction.observations.entry((*name).to_string()).or_default();
                    seen.push(Observation { pixel, point: id as u64 });
                }
            }
        }
        reconstruction
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> std::path::PathBuf {
        let path = std::env::temp_dir().join(format!("effloc-nvm-{name}-{}.nvm", std::process::id()));
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn reads_cameras_points_and_the_camera_of_named_images() {
        // b: world-to-camera a turn about y; its centre (1, 0, 0).
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let text = format!(
            "NVM_V3\n\n2\n./seq1/a.jpg 500 1 0 0 0 0 0 0 0 0\nseq1/b.jpg 510 {h} 0 {h} 0 1 0 0 0 0\n\n\
             1\n0.5 0.25 4 255 0 0 2 0 7 62.5 31.25 1 3 -10 2\n\n0\n"
        );
        let path = write("ok", &text);
        let nvm = read(&path).unwrap();
        assert_eq!(nvm.cameras.len(), 2);
        assert_eq!(nvm.cameras[0].name, "seq1/a.jpg");
        // Camera-to-world is the transpose: the same turn the other way.
        let c2w = rotation::matrix_from_quaternion(nvm.cameras[1].orientation);
        assert!((c2w[0][2] + 1.0).abs() < 1e-9 && (c2w[2][0] - 1.0).abs() < 1e-9, "{c2w:?}");
        assert_eq!(nvm.points[0].measurements, [(0, [62.5, 31.25]), (1, [-10.0, 2.0])]);
        let k = nvm.camera_for(&path, &["seq1/a.png", "seq1/b.png"], 640, 480).unwrap();
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (510.0, 510.0, 319.5, 239.5), "median focal, centred");
        let reconstruction = nvm.reconstruction(&path, &["seq1/a.png"], &k);
        assert_eq!(reconstruction.observations["seq1/a.png"], [Observation { pixel: [382.0, 270.75], point: 0 }]);
        assert!(!reconstruction.observations.contains_key("seq1/b.png"), "not a mapped view");
        let error = nvm.camera_for(&path, &["seq1/c.png"], 640, 480).unwrap_err().to_string();
        assert!(error.contains(".nvm") && error.contains("seq1/c.png"), "{error}");
        std::fs::remove_file(path).unwrap();
    }

    #[test]
    fn refuses_a_broken_file_a_distorted_camera_and_focal_lengths_apart() {
        for (text, needle) in [
            ("PLY\n", "not an NVM_V3"),
            ("NVM_V3\n2\na.jpg 500 1 0 0 0 0 0 0 0 0\n", "inside the camera list"),
            ("NVM_V3\n1\na.jpg 500 2 0 0 0 0 0 0 0 0\n", "unit quaternion"),
            ("NVM_V3\n1\na.jpg 500 1 0 0 0 0 0 0 0 0\n1\n0 0 1 0 0 0 1 5 0 1 1\n", "image 5 of 1"),
            ("NVM_V3\n1\na.jpg 500 1 0 0 0 0 0 0 0 0\n1\n0 0 1 0 0 0 2 0 0 1 1\n", "measurements"),
        ] {
            let path = write("broken", text);
            let error = read(&path).unwrap_err().to_string();
            assert!(error.contains(".nvm") && error.contains(needle), "{text:?}: {error}");
            std::fs::remove_file(path).unwrap();
        }
        let path = write("distorted", "NVM_V3\n2\na.jpg 500 1 0 0 0 0 0 0 -0.05 0\nb.jpg 500 1 0 0 0 0 0 0 -0.05 0\n");
        let error = read(&path).unwrap().camera_for(&path, &["a.png"], 640, 480).unwrap_err().to_string();
        assert!(error.contains("radial distortion") && error.contains("image_undistorter"), "{error}");
        std::fs::remove_file(path).unwrap();
        let path = write("apart", "NVM_V3\n2\na.jpg 500 1 0 0 0 0 0 0 0 0\nb.jpg 600 1 0 0 0 0 0 0 0 0\n");
        let error = read(&path).unwrap().camera_for(&path, &["a.png", "b.png"], 640, 480).unwrap_err().to_string();
        assert!(error.contains("focal lengths range 500.0..600.0"), "{error}");
        std::fs::remove_file(path).unwrap();
    }
}
