//! Local features of a frame: ORB (oriented FAST corners, rotated BRIEF descriptors)
//! on the grey image, through kornia-rs. The map's frames and every query go through
//! this one function, so their descriptors are comparable bit for bit.

use kornia_image::{Image, ImageSize};
use kornia_imgproc::features::OrbDetector;

/// An 8-bit grey image, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    /// Pixels across.
    pub width: u32,
    /// Pixels down.
    pub height: u32,
    /// One byte of luma per pixel, row after row.
    pub pixels: Vec<u8>,
}

impl GreyImage {
    /// Luma of interleaved RGB, as Pillow's `convert("L")`: (299 R + 587 G + 114 B) / 1000,
    /// rounded.
    pub fn from_rgb(width: u32, height: u32, rgb: &[u8]) -> GreyImage {
        let pixels = rgb
            .chunks_exact(3)
            .map(|p| ((299 * u32::from(p[0]) + 587 * u32::from(p[1]) + 114 * u32::from(p[2]) + 500) / 1000) as u8)
            .collect();
        GreyImage { width, height, pixels }
    }
}

/// One frame's keypoints (pixel centres at integers) and their 256-bit descriptors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Features {
    /// Each keypoint's pixel position.
    pub keypoints: Vec<[f32; 2]>,
    /// Its ORB descriptor, 256 bits.
    pub descriptors: Vec<[u8; 32]>,
}

impl Features {
    /// Keypoints found.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// None found.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }
}

/// Why a frame's features cannot be extracted.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// The pixels are not width x height.
    #[error("features: image {width}x{height} does not hold {len} pixels")]
    Size {
        /// Pixels across, as given.
        width: u32,
        /// Pixels down, as given.
        height: u32,
        /// Bytes there are.
        len: usize,
    },
    /// The detector's own error.
    #[error("features: {0}")]
    Detector(String),
}

/// The detector's settings. What the map was built with travels in the map, and a
/// query is described with the same.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FeatureParams {
    /// Most keypoints kept per frame (spread over the image by ORB-SLAM's quadtree).
    pub max_keypoints: usize,
    /// Pyramid levels and the scale between them.
    pub levels: usize,
    /// The size ratio of one pyramid level to the next.
    pub scale: f32,
}

impl Default for FeatureParams {
    fn default() -> Self {
        FeatureParams { max_keypoints: 1000, levels: 8, scale: 1.2 }
    }
}

/// ORB features of `image`. Runs on the calling thread's rayon pool (the refinement
/// pool when serving), which bounds its cores.
pub fn extract(image: &GreyImage, params: &FeatureParams) -> Result<Features, FeatureError> {
    let (w, h) = (image.width as usize, image.height as usize);
    if w.checked_mul(h) != Some(image.pixels.len()) {
        return Err(FeatureError::Size { width: image.width, height: image.height, len: image.pixels.len() });
    }
    let size = ImageSize { width: w, height: h };
    let img =
        Image::<u8, 1>::from_size_slice(size, &image.pixels).map_err(|e| FeatureError::Detector(e.to_string()))?;
    let detector = OrbDetector {
        n_keypoints: params.max_keypoints,
        n_scales: params.levels,
        downscale: params.scale,
        ..OrbDetector::default()
    };
    let orb = detector.detect_and_extract_u8(&img).map_err(|e| FeatureError::Detector(e.to_string()))?;
    Ok(Features { keypoints: orb.keypoints_xy, descriptors: orb.descriptors })
}
