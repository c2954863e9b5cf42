//! Decoded frame -> the network's input: resize the shorter side (Pillow's bilinear,
//! exactly), centre crop, then (v / 255 - mean) / std written straight into the
//! image's slot of a batch tensor.
//!
//! This is torchvision's `Resize(r)`, `CenterCrop(c)`, `ToTensor()`, `Normalize(m, s)`
//! on a Pillow image, step for step, with every size and statistic taken from the
//! model file.

use std::time::{Duration, Instant};

use crate::decode::{decode_cost, decode_rgb, DecodeError, ImageLimits, JpegScaling};
use crate::exif;
use crate::resample::{resize_crop, Rgb};

/// Why a frame could not be preprocessed: only its decoding can fail.
pub type PreprocessError = DecodeError;

/// Where the time went, for the response's `timing` and the histograms.
#[derive(Debug, Clone, Copy, Default)]
pub struct PreprocessTiming {
    /// The bytes to RGB8 pixels.
    pub decode: Duration,
    /// Resize, crop and normalisation into the tensor.
    pub transform: Duration,
}

/// What a model's metadata says of its input: the sizes and the channel statistics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PreprocessSpec {
    /// Shorter-side resize before the centre crop.
    pub resize: u32,
    /// The centre crop's side: the network's input size.
    pub crop: u32,
    /// Per-channel mean subtracted from the [0, 1] pixels.
    pub mean: [f32; 3],
    /// Per-channel standard deviation the pixels are divided by.
    pub std: [f32; 3],
}

/// The preprocessing of one model: sizes and statistics from its metadata.
#[derive(Debug, Clone)]
pub struct Preprocessor {
    resize: u32,
    crop: u32,
    /// Channel statistics of the model's training inputs, from its metadata.
    mean: [f32; 3],
    std: [f32; 3],
    limits: ImageLimits,
    jpeg: JpegScaling,
    apply_exif_orientation: bool,
}

impl Preprocessor {
    /// The exact pipeline: decoded pixels identical to Pillow's.
    pub fn new(spec: PreprocessSpec, limits: ImageLimits) -> Preprocessor {
        Preprocessor {
            resize: spec.resize,
            crop: spec.crop,
            mean: spec.mean,
            std: spec.std,
            limits,
            jpeg: JpegScaling::Exact,
            apply_exif_orientation: false,
        }
    }

    /// Turns frames upright by their EXIF orientation first (the reference does not).
    pub fn with_exif_orientation(mut self, apply: bool) -> Preprocessor {
        self.apply_exif_orientation = apply;
        self
    }

    /// With `dct_scaling`, JPEGs are decoded at the smallest n/8 scale that keeps
    /// the shorter side at least the resize size (faster; no longer bit-exact).
    pub fn with_dct_scaling(mut self, dct_scaling: bool) -> Preprocessor {
        self.jpeg = if dct_scaling { JpegScaling::KeepShorterSide(self.resize as usize) } else { JpegScaling::Exact };
        self
    }

    /// Bytes decoding `bytes` holds at its peak, from its header (what each kind really
    /// costs, `decode_cost`, plus the upright copy with `--exif-orientation apply`; 0 when
    /// the header is unreadable or over the limits: the decoder refuses those before
    /// allocating).
    pub fn decoded_bytes(&self, bytes: &[u8]) -> usize {
        let upright_copy = if self.apply_exif_orientation { 3 } else { 0 };
        decode_cost(bytes)
            .filter(|cost| self.limits.check(cost.width, cost.height).is_ok())
            .map_or(0, |cost| cost.bytes() + cost.width * cost.height * upright_copy)
    }

    /// Floats written by `prepare`.
    pub fn output_len(&self) -> usize {
        3 * (self.crop as usize).pow(2)
    }

    /// Decodes `bytes` and writes the normalised CHW tensor into `out`
    /// (`output_len()` floats).
    pub fn prepare(&self, bytes: &[u8], out: &mut [f32]) -> Result<PreprocessTiming, PreprocessError> {
        assert_eq!(out.len(), self.output_len(), "output slot has the wrong size");
        let started = Instant::now();
        let mut frame = decode_rgb(bytes, &self.limits, self.jpeg)?;
        if self.apply_exif_orientation {
            if let Some(orientation) = exif::orientation(bytes) {
                frame = exif::apply(frame, orientation);
            }
        }
        let decoded = Instant::now();
        let (w, h) = resized_size(frame.width, frame.height, self.resize as usize);
        let c = self.crop as usize;
        let (left, top) = (crop_offset(w, c), crop_offset(h, c));
        let src = Rgb { width: frame.width, height: frame.height, pixels: &frame.pixels };
        let cropped = resize_crop(&src, w, h, left, top, c, c);
        self.normalize(&cropped, out);
        Ok(PreprocessTiming { decode: decoded - started, transform: decoded.elapsed() })
    }

    /// Packed RGB8 (crop x crop) -> planar float32, as ToTensor + Normalize compute it.
    fn normalize(&self, rgb: &[u8], out: &mut [f32]) {
        let plane = (self.crop as usize).pow(2);
        let (r_out, rest) = out.split_at_mut(plane);
        let (g_out, b_out) = rest.split_at_mut(plane);
        let [mr, mg, mb] = self.mean;
        let [sr, sg, sb] = self.std;
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            // Same operations in the same order as torchvision, in float32.
            r_out[i] = (f32::from(px[0]) / 255.0 - mr) / sr;
            g_out[i] = (f32::from(px[1]) / 255.0 - mg) / sg;
            b_out[i] = (f32::from(px[2]) / 255.0 - mb) / sb;
        }
    }
}

/// torchvision's `Resize(size)` for an int size: the shorter side becomes `size`,
/// the longer `int(size * long / short)`.
pub(crate) fn resized_size(width: usize, height: usize, size: usize) -> (usize, usize) {
    let (short, long) = (width.min(height), width.max(height));
    let scaled_long = size * long / short;
    if width <= height {
        (size, scaled_long)
    } else {
        (scaled_long, size)
    }
}

/// torchvision's CenterCrop offset: `int(round((size - crop) / 2.0))`, and Python
/// rounds halves to even.
pub(crate) fn crop_offset(size: usize, crop: usize) -> usize {
    let twice = size - crop;
    let half = twice / 2;
    if twice % 2 == 1 && half % 2 == 1 {
        half + 1
    } else {
        half
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resize_matches_torchvision_sizes() {
        assert_eq!(resized_size(1280, 960, 256), (341, 256));
        assert_eq!(resized_size(640, 480, 256), (341, 256));
        assert_eq!(resized_size(480, 640, 256), (256, 341));
        assert_eq!(resized_size(300, 300, 256), (256, 256));
        assert_eq!(resized_size(1000, 999, 256), (256, 256));
    }

    #[test]
    fn crop_offset_rounds_half_to_even() {
        // round(42.5) = 42, round(43.5) = 44, round(0.5) = 0, round(1.5) = 2
        assert_eq!(crop_offset(341, 256), 42);
        assert_eq!(crop_offset(343, 256), 44);
        assert_eq!(crop_offset(257, 256), 0);
        assert_eq!(crop_offset(259, 256), 2);
        assert_eq!(crop_offset(256, 256), 0);
        assert_eq!(crop_offset(260, 256), 2);
    }
}
