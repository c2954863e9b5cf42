//! Bytes to the network's input: decode JPEG/PNG, resample as Pillow does, normalise.

#![warn(missing_docs)]

pub mod decode;
pub mod exif;
pub(crate) mod png_chunks;
pub mod preprocess;
pub mod resample;
