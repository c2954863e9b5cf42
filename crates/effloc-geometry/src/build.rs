//! Building a scene map from frames with known poses and registered depth: each
//! frame's ORB keypoints, lifted to scene points by the depth under them.
//!
//! A keypoint is kept only where its depth is measured and smooth (every depth in
//! its 3 x 3 neighbourhood within 2 % of the centre's): at an object's edge a corner
//! lies on two surfaces, and its depth pixel may belong to either.

use std::path::{Path, PathBuf};

use super::camera::Intrinsics;
use super::features::{self, FeatureError, FeatureParams, GreyImage};
use super::map::MapFrame;
use super::rotation;
use super::view::{FrameView, ViewGrid};

/// A 16-bit depth map in millimetres, registered to the colour image (0: none).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Pixels across.
    pub width: u32,
    /// Pixels down.
    pub height: u32,
    /// Row after row.
    pub millimetres: Vec<u16>,
}

/// One frame to map: its name (as the model's scene index names it), pose and files.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Its name in the scene index (`seq-01/frame-000000.color.png`).
    pub name: String,
    /// The colour image.
    pub colour: PathBuf,
    /// Its registered depth map (absent where the layout has a reconstruction instead).
    pub depth: PathBuf,
    /// Camera centre and camera-to-world rotation (w-first).
    pub position: [f64; 3],
    /// Camera-to-world rotation, w-first unit quaternion.
    pub orientation: [f64; 4],
}

/// A split as its layout records it: the views, the camera where the layout records
/// one (COLMAP's cameras.txt, Cambridge's model), and the points of its reconstruction
/// where it has them (checked against the poses at build time).
#[derive(Debug, Clone, Default)]
pub struct RecordedSplit {
    /// Its frames, in the layout's order.
    pub views: Vec<View>,
    /// The camera, where the layout records one.
    pub camera: Option<Intrinsics>,
    /// The 3D points and their 2D observations, where the layout has them.
    pub reconstruction: Option<super::reconstruction::Reconstruction>,
}

/// Why a map cannot be built; the message names the file.
#[derive(Debug, thiserror::Error)]
pub enum BuildError {
    /// A file is missing, unreadable or inconsistent with the others.
    #[error("{path}: {problem}")]
    File {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// The features of a frame cannot be extracted.
    #[error("{0}")]
    Features(#[from] FeatureError),
}

fn file_error(path: &Path, problem: impl std::fmt::Display) -> BuildError {
    BuildError::File { path: path.to_path_buf(), problem: problem.to_string() }
}

/// The colour image's grey pixels.
pub fn read_grey(path: &Path) -> Result<GreyImage, BuildError> {
    let img = read_rgb(path)?;
    Ok(GreyImage::from_rgb(img.width(), img.height(), img.as_raw()))
}

/// An image file's pixels as 8-bit RGB.
fn read_rgb(path: &Path) -> Result<image::RgbImage, BuildError> {
    Ok(image::open(path).map_err(|e| file_error(path, e))?.to_rgb8())
}

/// A 16-bit greyscale PNG of millimetres (7-Scenes' and the synthetic room's format).
pub fn read_depth(path: &Path) -> Result<DepthMap, BuildError> {
    let img = image::open(path).map_err(|e| file_error(path, e))?;
    let image::DynamicImage::ImageLuma16(depth) = img else {
        return Err(file_error(path, "a depth map must be a 16-bit greyscale PNG of millimetres"));
    };
    Ok(DepthMap { width: depth.width(), height: depth.height(), millimetres: depth.into_raw() })
}

/// Depth (metres) at pixel (u, v), when it is measured and smooth around it.
fn smooth_depth(depth: &DepthMap, u: f32, v: f32) -> Option<f64> {
    let (x, y) = (u.round() as i64, v.round() as i64);
    let (w, h) = (i64::from(depth.width), i64::from(depth.height));
    if x < 1 || y < 1 || x >= w - 1 || y >= h - 1 {
        return None;
    }
    let at = |x: i64, y: i64| depth.millimetres[(y * w + x) as usize];
    let centre = at(x, y);
    if centre == 0 {
        return None;
    }
    let tolerance = f64::from(centre) * 0.02;
    for dy in -1..=1 {
        for dx in -1..=1 {
            let d = at(x + dx, y + dy);
            if d == 0 || (f64::from(d) - f64::from(centre)).abs() > tolerance {
                return None;
            }
        }
    }
    Some(f64::from(centre) / 1000.0)
}

/// A frame of the map from its grey image, depth and pose.
pub fn map_frame(
    name: &str,
    grey: &GreyImage,
    depth: &DepthMap,
    position: [f64; 3],
    orientation: [f64; 4],
    k: &Intrinsics,
    params: &FeatureParams,
) -> Result<MapFrame, BuildError> {
    let found = features::extract(grey, params)?;
    let r = rotation::matrix_from_quaternion(orientation);
    let mut descriptors = Vec::with_capacity(found.len());
    let mut points = Vec::with_capacity(found.len());
    for (kp, d) in found.keypoints.iter().zip(&found.descriptors) {
        let Some(z) = smooth_depth(depth, kp[0], kp[1]) else { continue };
        let c = k.back_project(f64::from(kp[0]), f64::from(kp[1]), z);
        let w = rotation::apply(&r, c);
        descriptors.push(*d);
        points.push([(w[0] + position[0]) as f32, (w[1] + position[1]) as f32, (w[2] + position[2]) as f32]);
    }
    Ok(MapFrame {
        name: name.to_string(),
        position: position.map(|v| v as f32),
        orientation: orientation.map(|v| v as f32),
        descriptors,
        points,
        view: None,
    })
}

/// The image at `path` must be the size the intrinsics are for.
pub fn check_camera(path: &Path, grey: &GreyImage, k: &Intrinsics) -> Result<(), BuildError> {
    if (grey.width, grey.height) != (k.width, k.height) {
        return Err(file_error(
            path,
            format!("image is {}x{} but the intrinsics are for {}x{}", grey.width, grey.height, k.width, k.height),
        ));
    }
    Ok(())
}

/// Maps one view from its files; the depth must be the colour image's size. With a
/// `grid`, the frame carries its coarse view on it too (colour and depth per cell).
pub fn map_view(
    view: &View,
    k: &Intrinsics,
    params: &FeatureParams,
    grid: Option<ViewGrid>,
) -> Result<MapFrame, BuildError> {
    // The colours are kept for the view; the grey image is `read_grey`'s.
    let rgb = read_rgb(&view.colour)?;
    let grey = GreyImage::from_rgb(rgb.width(), rgb.height(), rgb.as_raw());
    if !view.depth.exists() {
        return Err(file_error(
            &view.depth,
            "no depth map beside the colour image (effloc map build --geometry triangulate maps a scene \
             from its poses alone)",
        ));
    }
    let depth = read_depth(&view.depth)?;
    if (depth.width, depth.height) != (grey.width, grey.height) {
        return Err(file_error(
            &view.depth,
            format!(
                "depth is {}x{} but its colour image is {}x{}: depth must be registered to colour \
                 (7-Scenes' own depth is not; use rendered, registered depth such as DSAC*'s)",
                depth.width, depth.height, grey.width, grey.height
            ),
        ));
    }
    check_camera(&view.colour, &grey, k)?;
    let mut frame = map_frame(&view.name, &grey, &depth, view.position, view.orientation, k, params)?;
    if let Some(grid) = grid {
        frame.view =
            Some(FrameView::new(grey.width, grey.height, rgb.as_raw(), &depth.millimetres, grid).ok_or_else(|| {
                file_error(&view.colour, format!("too small for {} x {} view cells", grid.columns, grid.rows))
            })?);
    }
    Ok(frame)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_is_kept_only_where_it_is_measured_and_smooth() {
        let (w, h) = (8u32, 6u32);
        let mut mm = vec![2000u16; (w * h) as usize];
        mm[(3 * w + 5) as usize] = 0; // a hole at (5, 3)
        mm[(2 * w + 2) as usize] = 2100; // a step next to (1, 1) .. (3, 3)
        let depth = DepthMap { width: w, height: h, millimetres: mm };
        assert_eq!(smooth_depth(&depth, 6.0, 1.0), Some(2.0));
        assert_eq!(smooth_depth(&depth, 4.6, 3.2), None, "next to the hole");
        assert_eq!(smooth_depth(&depth, 2.0, 2.0), None, "on the step");
        assert_eq!(smooth_depth(&depth, 0.0, 3.0), None, "on the border");
    }

    #[test]
    fn a_view_without_depth_names_its_file_and_the_other_way() {
        let dir = std::env::temp_dir().join(format!("effloc-build-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let colour = dir.join("frame-000000.color.png");
        image::RgbImage::new(64, 48).save(&colour).unwrap();
        let view = View {
            name: "seq-01/frame-000000.color.png".into(),
            colour,
            depth: dir.join("frame-000000.depth.png"),
            position: [0.0; 3],
            orientation: [1.0, 0.0, 0.0, 0.0],
        };
        let k = Intrinsics { width: 64, height: 48, fx: 50.0, fy: 50.0, cx: 31.5, cy: 23.5 };
        let error = map_view(&view, &k, &FeatureParams::default(), None).unwrap_err().to_string();
        assert!(error.contains("frame-000000.depth.png") && error.contains("--geometry triangulate"), "{error}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
