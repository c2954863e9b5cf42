//! Image bytes -> packed RGB8. JPEG through libjpeg-turbo (the decoder Pillow ships,
//! with the same defaults: accurate integer IDCT, fancy chroma upsampling), so that
//! decoded pixels match the Python reference; PNG through the `image` crate. The
//! header's dimensions are checked before any pixel buffer is allocated.

use std::cell::RefCell;
use std::io::Cursor;

use image::{ImageFormat, ImageReader, Limits};

#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    #[error("the request body is empty; send the image bytes")]
    Empty,
    #[error("unsupported image format; send a JPEG or PNG")]
    UnsupportedFormat,
    #[error("cannot decode the image: {0}")]
    Undecodable(String),
    #[error("image is {width}x{height}; its shorter side must be at least {min_side} px")]
    TooSmall { width: usize, height: usize, min_side: usize },
    #[error("image is {width}x{height} = {pixels} pixels, over the limit of {max_pixels}")]
    TooManyPixels { width: usize, height: usize, pixels: u64, max_pixels: u64 },
}

#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    /// Width x height above which an image is refused before it is decoded.
    pub max_pixels: u64,
    pub min_side: u32,
}

pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

thread_local! {
    // A TurboJPEG handle per worker thread, reused across images.
    static JPEG: RefCell<Option<turbojpeg::Decompressor>> = const { RefCell::new(None) };
}

impl ImageLimits {
    fn check(&self, width: usize, height: usize) -> Result<(), DecodeError> {
        let pixels = width as u64 * height as u64;
        if pixels > self.max_pixels {
            return Err(DecodeError::TooManyPixels { width, height, pixels, max_pixels: self.max_pixels });
        }
        if width.min(height) < self.min_side as usize {
            return Err(DecodeError::TooSmall { width, height, min_side: self.min_side as usize });
        }
        Ok(())
    }
}

/// How far a JPEG may be downscaled inside the decoder (libjpeg-turbo's scaled
/// IDCT, factors n/8), trading exactness for speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JpegScaling {
    /// Full-size decode: pixels identical to Pillow's.
    Exact,
    /// The smallest n/8 that keeps the shorter side at least this many pixels.
    KeepShorterSide(usize),
}

/// The frame's (width, height), from its header alone; `None` when the header does not
/// say (the decoder will refuse it).
pub fn decoded_size(bytes: &[u8]) -> Option<(usize, usize)> {
    let (width, height) = match image::guess_format(bytes).ok()? {
        ImageFormat::Jpeg => {
            let header = turbojpeg::read_header(bytes).ok()?;
            (header.width, header.height)
        }
        ImageFormat::Png => {
            let mut reader = ImageReader::new(Cursor::new(bytes));
            reader.set_format(ImageFormat::Png);
            let (w, h) = reader.into_dimensions().ok()?;
            (w as usize, h as usize)
        }
        _ => return None,
    };
    Some((width, height))
}

pub fn decode_rgb(bytes: &[u8], limits: &ImageLimits, scaling: JpegScaling) -> Result<RgbImage, DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    match image::guess_format(bytes) {
        Ok(ImageFormat::Jpeg) => decode_jpeg(bytes, limits, scaling),
        Ok(ImageFormat::Png) => decode_png(bytes, limits),
        _ => Err(DecodeError::UnsupportedFormat),
    }
}

fn decode_jpeg(bytes: &[u8], limits: &ImageLimits, scaling: JpegScaling) -> Result<RgbImage, DecodeError> {
    JPEG.with(|cell| {
        let mut cell = cell.borrow_mut();
        let decompressor = match cell.as_mut() {
            Some(d) => d,
            None => cell.insert(turbojpeg::Decompressor::new().map_err(undecodable_jpeg)?),
        };
        let result = decode_jpeg_with(decompressor, bytes, limits, scaling);
        if result.is_err() {
            // A TurboJPEG handle that saw corrupt data can misreport the next
            // header (as 0x0): start the next image with a fresh one.
            *cell = None;
        }
        result
    })
}

fn undecodable_jpeg(e: turbojpeg::Error) -> DecodeError {
    DecodeError::Undecodable(e.to_string())
}

/// TurboJPEG's TJSCALED: a dimension scaled by num/8, rounded up.
fn scaled(dimension: usize, eighths: usize) -> usize {
    (dimension * eighths).div_ceil(8)
}

fn decode_jpeg_with(
    decompressor: &mut turbojpeg::Decompressor,
    bytes: &[u8],
    limits: &ImageLimits,
    scaling: JpegScaling,
) -> Result<RgbImage, DecodeError> {
    let header = decompressor.read_header(bytes).map_err(undecodable_jpeg)?;
    limits.check(header.width, header.height)?;
    let eighths = match scaling {
        JpegScaling::Exact => 8,
        JpegScaling::KeepShorterSide(min) => {
            let short = header.width.min(header.height);
            (1..=8).find(|&n| scaled(short, n) >= min).unwrap_or(8)
        }
    };
    // Asking for a smaller output makes tjDecompress2 use that scaled IDCT.
    let (width, height) = (scaled(header.width, eighths), scaled(header.height, eighths));
    // CMYK and YCCK JPEGs (print workflows, some scanners) decode to CMYK (libjpeg
    // turns YCCK into CMYK itself); libjpeg-turbo cannot convert them to RGB.
    let cmyk = matches!(header.colorspace, turbojpeg::Colorspace::CMYK | turbojpeg::Colorspace::YCCK);
    let (format, channels) = if cmyk { (turbojpeg::PixelFormat::CMYK, 4) } else { (turbojpeg::PixelFormat::RGB, 3) };
    let mut pixels = vec![0u8; width * height * channels];
    let output = turbojpeg::Image { pixels: pixels.as_mut_slice(), width, pitch: width * channels, height, format };
    // Truncated or corrupt data is an error here (as in Pillow), not a grey image.
    decompressor.decompress(bytes, output).map_err(undecodable_jpeg)?;
    if cmyk {
        pixels = cmyk_to_rgb_as_pillow(&pixels);
    }
    Ok(RgbImage { width, height, pixels })
}

/// Pillow's conversion of a JPEG's CMYK to RGB, integer for integer: it reads the
/// values inverted (rawmode "CMYK;I", Adobe's convention, which Photoshop and Pillow
/// itself write), then r = (255 - k) - c (255 - k) / 255, rounded as its MULDIV255.
fn cmyk_to_rgb_as_pillow(cmyk: &[u8]) -> Vec<u8> {
    fn muldiv255(a: u32, b: u32) -> u32 {
        let t = a * b + 128;
        ((t >> 8) + t) >> 8
    }
    let mut rgb = Vec::with_capacity(cmyk.len() / 4 * 3);
    for pixel in cmyk.chunks_exact(4) {
        // Inverted: raw = 255 - ink, so 255 - k_ink is the raw k.
        let not_k = u32::from(pixel[3]);
        for &raw in &pixel[..3] {
            let ink = 255 - u32::from(raw);
            rgb.push(not_k.saturating_sub(muldiv255(ink, not_k)) as u8);
        }
    }
    rgb
}

fn decode_png(bytes: &[u8], limits: &ImageLimits) -> Result<RgbImage, DecodeError> {
    let reader = || {
        let mut r = ImageReader::new(Cursor::new(bytes));
        r.set_format(ImageFormat::Png);
        r
    };
    let undecodable = |e: image::ImageError| DecodeError::Undecodable(e.to_string());
    let (width, height) = reader().into_dimensions().map_err(undecodable)?;
    limits.check(width as usize, height as usize)?;
    let mut bounded = Limits::default();
    bounded.max_image_width = Some(width);
    bounded.max_image_height = Some(height);
    // 16-bit RGBA of the declared size, with room for the decoder's own buffers.
    bounded.max_alloc = Some(u64::from(width) * u64::from(height) * 8 * 2 + (64 << 20));
    let mut reader = reader();
    reader.limits(bounded);
    // The png crate (0.18) panics on some malformed files (a palette shorter than one
    // entry, found by fuzzing): that is an undecodable image, not a failed request.
    let decoded = std::panic::catch_unwind(move || reader.decode())
        .map_err(|_| DecodeError::Undecodable("malformed PNG (the decoder gave up)".into()))?;
    let rgb = decoded.map_err(undecodable)?.into_rgb8();
    Ok(RgbImage { width: width as usize, height: height as usize, pixels: rgb.into_raw() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> Vec<u8> {
        std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)).unwrap()
    }

    const ANY: ImageLimits = ImageLimits { max_pixels: u64::MAX, min_side: 1 };

    #[test]
    fn dct_scaling_picks_the_smallest_eighth_that_keeps_the_shorter_side() {
        let big = fixture("plaza_1280x960_q90.jpg");
        let exact = decode_rgb(&big, &ANY, JpegScaling::Exact).unwrap();
        assert_eq!((exact.width, exact.height), (1280, 960));
        // 960 * 3/8 = 360 >= 256 > 960 * 2/8
        let scaled = decode_rgb(&big, &ANY, JpegScaling::KeepShorterSide(256)).unwrap();
        assert_eq!((scaled.width, scaled.height, scaled.pixels.len()), (480, 360, 480 * 360 * 3));
        // 480 * 5/8 = 300 >= 256 > 480 * 4/8
        let small = decode_rgb(&fixture("street_640x480_q90.jpg"), &ANY, JpegScaling::KeepShorterSide(256)).unwrap();
        assert_eq!((small.width, small.height), (400, 300));
    }

    #[test]
    fn cmyk_converts_as_pillow() {
        // Raw (inverted) values: 255 is no ink. White, black ink, full CMY, half K.
        let raw = [255, 255, 255, 255, 255, 255, 255, 0, 0, 0, 0, 255, 255, 0, 255, 128];
        assert_eq!(cmyk_to_rgb_as_pillow(&raw), [255, 255, 255, 0, 0, 0, 0, 0, 0, 128, 0, 128]);
    }

    /// YCCK (what libjpeg writes for CMYK input by default): libjpeg turns it back
    /// into CMYK, then the same conversion as for CMYK JPEGs.
    #[test]
    fn ycck_jpegs_decode_like_their_cmyk_pixels() {
        let (width, height) = (64, 48);
        let cmyk: Vec<u8> = (0..width * height)
            .flat_map(|i| {
                let (x, y) = ((i % width) as u32, (i / width) as u32);
                [(x * 4) as u8, (y * 5) as u8, ((x + y) * 2) as u8, 200 + (x % 50) as u8]
            })
            .collect();
        let image = turbojpeg::Image {
            pixels: cmyk.as_slice(),
            width,
            pitch: width * 4,
            height,
            format: turbojpeg::PixelFormat::CMYK,
        };
        let mut compressor = turbojpeg::Compressor::new().unwrap();
        compressor.set_quality(100);
        compressor.set_subsamp(turbojpeg::Subsamp::None);
        let jpeg = compressor.compress_to_vec(image).unwrap();
        let header = turbojpeg::Decompressor::new().unwrap().read_header(&jpeg).unwrap();
        assert_eq!(header.colorspace, turbojpeg::Colorspace::YCCK);
        let decoded = decode_rgb(&jpeg, &ANY, JpegScaling::Exact).unwrap();
        let expected = cmyk_to_rgb_as_pillow(&cmyk);
        let worst = decoded.pixels.iter().zip(&expected).map(|(a, b)| a.abs_diff(*b)).max().unwrap();
        // Lossy coding of the four channels (quality 100), nothing more.
        assert!(worst <= 3, "YCCK decoded {worst} levels away from its CMYK pixels");
    }

    #[test]
    fn limits_are_checked_from_the_header() {
        let big = fixture("plaza_1280x960_q90.jpg");
        let tight = ImageLimits { max_pixels: 1280 * 960 - 1, min_side: 1 };
        assert!(matches!(decode_rgb(&big, &tight, JpegScaling::Exact), Err(DecodeError::TooManyPixels { .. })));
        let picky = ImageLimits { max_pixels: u64::MAX, min_side: 961 };
        assert!(matches!(decode_rgb(&big, &picky, JpegScaling::Exact), Err(DecodeError::TooSmall { .. })));
        assert!(matches!(decode_rgb(&[], &ANY, JpegScaling::Exact), Err(DecodeError::Empty)));
        assert!(matches!(decode_rgb(b"GIF89a....", &ANY, JpegScaling::Exact), Err(DecodeError::UnsupportedFormat)));
    }
}
