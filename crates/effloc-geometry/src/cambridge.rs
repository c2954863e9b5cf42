//! Cambridge Landmarks' layout, as `effloc.data.cambridge` reads it for training:
//! `dataset_train.txt` / `dataset_test.txt`, three header lines, then
//! `seqN/frameXXXXX.png X Y Z W P Q R` (the camera centre and the world-to-camera
//! quaternion, VisualSFM's convention), and `reconstruction.nvm`, the VisualSFM model
//! the poses come from: its focal lengths are the map's camera and its points check the
//! poses ([`super::reconstruction`]). Frames are named as the files list them, as the
//! model's scene index names them. The layout has no depth: its maps are triangulated
//! (`--geometry triangulate`), unless depth maps `NAME.depth.png` lie beside the images
//! (the synthetic room writes them).

use std::path::Path;

use super::build::{RecordedSplit, View};
use super::nvm;
use super::rotation;
use super::sevenscenes::DatasetError;

/// The split files, and the model beside them.
pub const TRAIN_FILE: &str = "dataset_train.txt";
/// The test split's file.
pub const TEST_FILE: &str = "dataset_test.txt";
/// The scene's reconstruction (VisualSFM's format).
pub const MODEL_FILE: &str = "reconstruction.nvm";
const HEADER_LINES: usize = 3;

fn error(path: &Path, problem: impl std::fmt::Display) -> DatasetError {
    DatasetError::File { path: path.to_path_buf(), problem: problem.to_string() }
}

/// Whether `root` is laid out as Cambridge Landmarks.
pub fn is_layout(root: &Path) -> bool {
    root.join(TRAIN_FILE).is_file()
}

/// The views of one split file.
fn read_views(root: &Path, list: &Path) -> Result<Vec<View>, DatasetError> {
    let text = std::fs::read_to_string(list).map_err(|e| error(list, e))?;
    let mut views = Vec::new();
    for (number, line) in text.lines().enumerate().skip(HEADER_LINES) {
        let at = |problem: String| error(list, format!("line {}: {problem}", number + 1));
        let fields: Vec<&str> = line.split_whitespace().collect();
        if fields.is_empty() {
            continue;
        }
        let values: Option<Vec<f64>> =
            fields.get(1..).map(|v| v.iter().filter_map(|f| f.parse::<f64>().ok().filter(|x| x.is_finite())).collect());
        let values = values
            .filter(|v| fields.len() == 8 && v.len() == 7)
            .ok_or_else(|| at(format!("expected `IMAGE X Y Z W P Q R` (7 finite numbers), got {:?}", line.trim())))?;
        let q = [values[3], values[4], values[5], values[6]];
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > 1e-3 {
            return Err(at(format!("the quaternion is not a unit quaternion (|q| = {norm:.6})")));
        }
        let colour = root.join(fields[0]);
        if !colour.is_file() {
            return Err(error(&colour, format!("{} lists this image but it does not exist", list.display())));
        }
        let world_to_camera = rotation::matrix_from_quaternion(q.map(|v| v / norm));
        views.push(View {
            name: fields[0].to_string(),
            depth: colour.with_extension("depth.png"),
            colour,
            position: [values[0], values[1], values[2]],
            orientation: rotation::quaternion_from_matrix(&rotation::transpose(&world_to_camera)),
        });
    }
    if views.is_empty() {
        return Err(error(list, "lists no images"));
    }
    Ok(views)
}

/// The frames of `split` (train or test) under `root`.
pub fn read_split_views(root: &Path, split: &str) -> Result<Vec<View>, DatasetError> {
    let file = match split {
        "train" => TRAIN_FILE,
        "test" => TEST_FILE,
        other => return Err(error(root, format!("no split {other:?}: Cambridge Landmarks has train and test"))),
    };
    read_views(root, &root.join(file))
}

/// The frames of `split` (train or test) under `root`, with the camera and points of
/// its `reconstruction.nvm` where there is one.
pub fn read_split(root: &Path, split: &str) -> Result<RecordedSplit, DatasetError> {
    let views = read_split_views(root, split)?;
    let model = root.join(MODEL_FILE);
    if !model.is_file() {
        return Ok(RecordedSplit { views, camera: None, reconstruction: None });
    }
    let nvm = nvm::read(&model)?;
    let (width, height) = image::image_dimensions(&views[0].colour).map_err(|e| error(&views[0].colour, e))?;
    let names: Vec<&str> = views.iter().map(|v| v.name.as_str()).collect();
    let camera = nvm.camera_for(&model, &names, width, height)?;
    let reconstruction = nvm.reconstruction(&model, &names, &camera);
    Ok(RecordedSplit { views, camera: Some(camera), reconstruction: Some(reconstruction) })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("effloc-cambridge-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("seq1")).unwrap();
        for name in ["seq1/frame00000.png", "seq1/frame00001.png"] {
            image::RgbImage::new(8, 6).save(dir.join(name)).unwrap();
        }
        dir
    }

    const HEADER: &str = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n";

    #[test]
    fn reads_poses_as_centre_and_world_to_camera_and_the_camera_of_the_model() {
        let dir = scratch("ok");
        // frame00001: world-to-camera a turn about y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let train = format!("{HEADER}seq1/frame00000.png 1 2 3 1 0 0 0\nseq1/frame00001.png 0 0 1 {h} 0 {h} 0\n");
        std::fs::write(dir.join(TRAIN_FILE), train).unwrap();
        let split = read_split(&dir, "train").unwrap();
        assert_eq!(split.views.len(), 2);
        assert_eq!(split.views[0].name, "seq1/frame00000.png");
        assert_eq!(split.views[0].position, [1.0, 2.0, 3.0]);
        assert!(split.camera.is_none() && split.reconstruction.is_none(), "no model: --intrinsics needed");
        let c2w = rotation::matrix_from_quaternion(split.views[1].orientation);
        assert!((c2w[0][2] + 1.0).abs() < 1e-9 && (c2w[2][0] - 1.0).abs() < 1e-9, "the inverse: {c2w:?}");
        std::fs::write(
            dir.join(MODEL_FILE),
            "NVM_V3\n\n2\nseq1/frame00000.jpg 9 1 0 0 0 1 2 3 0 0\nseq1/frame00001.jpg 9 1 0 0 0 0 0 1 0 0\n0\n",
        )
        .unwrap();
        let split = read_split(&dir, "train").unwrap();
        let k = split.camera.unwrap();
        assert_eq!((k.width, k.height, k.fx, k.cx, k.cy), (8, 6, 9.0, 3.5, 2.5));
        let error = read_split(&dir, "test").unwrap_err().to_string();
        assert!(error.contains(TEST_FILE), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_broken_line_or_a_missing_image_names_the_file() {
        let dir = scratch("broken");
        for (train, needle) in [
            (format!("{HEADER}seq1/frame00000.png 1 2 3 1 0 0\n"), "line 4"),
            (format!("{HEADER}seq1/frame00000.png 1 2 3 2 0 0 0\n"), "unit quaternion"),
            (format!("{HEADER}seq1/frame00009.png 1 2 3 1 0 0 0\n"), "frame00009.png"),
            (HEADER.to_string(), "lists no images"),
        ] {
            std::fs::write(dir.join(TRAIN_FILE), train).unwrap();
            let error = read_split(&dir, "train").unwrap_err().to_string();
            assert!(error.contains(needle), "{error}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
