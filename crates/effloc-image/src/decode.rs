//! Image bytes -> packed RGB8. JPEG through libjpeg-turbo (the decoder Pillow ships,
//! with the same defaults: accurate integer IDCT, fancy chroma upsampling), so that
//! decoded pixels match the Python reference; PNG through the `image` crate. The
//! header's dimensions are checked before any pixel buffer is allocated.

use std::cell::RefCell;
use std::io::Cursor;

use image::{ImageFormat, ImageReader, Limits};

use super::png_chunks;

/// Why an upload is no frame the service decodes: each refused from the header where it
/// can be, before a pixel is allocated.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// No bytes at all.
    #[error("the request body is empty; send the image bytes")]
    Empty,
    /// Neither JPEG nor PNG by its first bytes.
    #[error("unsupported image format; send a JPEG or PNG")]
    UnsupportedFormat,
    /// A JPEG or PNG the decoder cannot read (truncated, corrupt): the decoder's words.
    #[error("cannot decode the image: {0}")]
    Undecodable(String),
    /// Its shorter side is under `--min-image-side`.
    #[error("image is {width}x{height}; its shorter side must be at least {min_side} px")]
    TooSmall {
        /// Pixels across, as the header says.
        width: usize,
        /// Pixels down, as the header says.
        height: usize,
        /// The least shorter side allowed.
        min_side: usize,
    },
    /// Over `--max-pixels`: refused from its header, before it is decoded.
    #[error("image is {width}x{height} = {pixels} pixels, over the limit of {max_pixels}")]
    TooManyPixels {
        /// Pixels across, as the header says.
        width: usize,
        /// Pixels down, as the header says.
        height: usize,
        /// `width` x `height`.
        pixels: u64,
        /// The limit it is over.
        max_pixels: u64,
    },
    /// Longer than [`MAX_ASPECT_RATIO`] times its shorter side.
    #[error("image is {width}x{height}; its longer side may be at most {MAX_ASPECT_RATIO} times its shorter")]
    Elongated {
        /// Pixels across, as the header says.
        width: usize,
        /// Pixels down, as the header says.
        height: usize,
    },
    #[error(
        "progressive JPEG of {width}x{height} in {scans} scans: each scan passes over every pixel, and \
         scans x pixels may be at most {MAX_SCAN_PIXELS} (e.g. 24 scans at 50 megapixels; cameras write ~10)"
    )]
    /// A progressive JPEG whose scans would pass over its pixels too often.
    TooManyScans {
        /// Pixels across, as the header says.
        width: usize,
        /// Pixels down, as the header says.
        height: usize,
        /// Scans counted in the file before decoding.
        scans: usize,
    },
}

/// The longest side over the shorter that a frame may have. Camera frames are 4:3 to
/// 16:9, equirectangular panoramas 2:1; a 32 x 1,400,000 strip is an attack on the
/// resampler, whose buffers scale with the resized longer side.
pub const MAX_ASPECT_RATIO: usize = 10;

/// What an image may be to be decoded (`--max-pixels`, `--min-image-side`).
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    /// Width x height above which an image is refused before it is decoded.
    pub max_pixels: u64,
    /// The least shorter side, in pixels, of a frame the network can use.
    pub min_side: u32,
}

/// A decoded frame: packed RGB8, row after row.
pub struct RgbImage {
    /// Pixels across.
    pub width: usize,
    /// Pixels down.
    pub height: usize,
    /// `width` x `height` x 3 bytes.
    pub pixels: Vec<u8>,
}

thread_local! {
    // A TurboJPEG handle per worker thread, reused across images.
    static JPEG: RefCell<Option<turbojpeg::Decompressor>> = const { RefCell::new(None) };
}

impl ImageLimits {
    /// Whether an image of this size is accepted at all (from its header).
    pub(crate) fn check(&self, width: usize, height: usize) -> Result<(), DecodeError> {
        let pixels = width as u64 * height as u64;
        if pixels > self.max_pixels {
            return Err(DecodeError::TooManyPixels { width, height, pixels, max_pixels: self.max_pixels });
        }
        if width.min(height) < self.min_side as usize {
            return Err(DecodeError::TooSmall { width, height, min_side: self.min_side as usize });
        }
        if width.max(height) > width.min(height).saturating_mul(MAX_ASPECT_RATIO) {
            return Err(DecodeError::Elongated { width, height });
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

/// What decoding an image holds at its peak, from its header: the bytes per pixel of
/// every full-size buffer alive at once. Reserved in the byte budget before decoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct DecodeCost {
    pub width: usize,
    pub height: usize,
    pub bytes_per_pixel: usize,
}

impl DecodeCost {
    pub fn bytes(&self) -> usize {
        self.width * self.height * self.bytes_per_pixel
    }
}

/// Below this, libjpeg's and the png crate's own buffers (rows, Huffman state) are
/// not worth counting apart; every kind reserves at least it.
const MIN_BYTES_PER_PIXEL: usize = 4;

/// `None` when the header does not say (the decoder will refuse the image).
pub(crate) fn decode_cost(bytes: &[u8]) -> Option<DecodeCost> {
    let (width, height, bytes_per_pixel) = match image::guess_format(bytes).ok()? {
        ImageFormat::Jpeg => {
            let header = turbojpeg::read_header(bytes).ok()?;
            // CMYK (or YCCK) is decoded to 4 bytes a pixel, then converted to RGB.
            let output = match header.colorspace {
                turbojpeg::Colorspace::CMYK | turbojpeg::Colorspace::YCCK => 4 + 3,
                _ => 3,
            };
            // A progressive JPEG keeps every DCT coefficient of the image (2 bytes per
            // sample, up to 3 samples a pixel) until its last scan.
            let coefficients = if is_progressive_jpeg(bytes) { 6 } else { 0 };
            (header.width, header.height, output + coefficients)
        }
        ImageFormat::Png => {
            // From IHDR itself: reading the header through the decoder would inflate a
            // colour profile here, on the request's async task (png_chunks).
            let png_chunks::PngHeader { width, height, bit_depth, color_type } = png_chunks::header(bytes)?;
            // A tRNS chunk makes grey and RGB decode with an alpha channel.
            let alpha = usize::from(png_chunks::has_transparency(bytes) && matches!(color_type, 0 | 2));
            let channels = alpha
                + match color_type {
                    0 => 1, // grey
                    2 => 3, // RGB
                    3 => 4, // palette, expanded to RGB(A)
                    4 => 2, // grey + alpha
                    _ => 4, // RGBA
                };
            let native = channels * if bit_depth == 16 { 2 } else { 1 };
            // Then the RGB8 copy, unless the decoded image is RGB8 already.
            let copy = if (color_type, bit_depth, alpha) == (2, 8, 0) { 0 } else { 3 };
            // A file with a colour profile is copied without it before decoding.
            let (width, height) = (width as usize, height as usize);
            let profile_copy = if png_chunks::has_profile(bytes) {
                bytes.len().div_ceil(width.saturating_mul(height).max(1))
            } else {
                0
            };
            (width, height, native + copy + profile_copy)
        }
        _ => return None,
    };
    Some(DecodeCost { width, height, bytes_per_pixel: bytes_per_pixel.max(MIN_BYTES_PER_PIXEL) })
}

/// Scans a JPEG may have: a progressive one has about 10; libjpeg-turbo's own tools
/// suggest limiting them to 500.
const MAX_JPEG_SCANS: usize = 100;

/// The work a JPEG may ask of the decoder, as scans x pixels: every scan of a
/// progressive JPEG passes over the whole image's coefficients. Served answers measured
/// here, 7000 x 7000 pixels: 10 scans (the library's own progression) 0.37 s, 100
/// one-coefficient scans (152 kB) 0.61 s, 99 successive-approximation scans (1.6 MB)
/// 1.3 s. This bound keeps a 50-megapixel camera progressive (10-12 scans) and refuses
/// both crafted files; the worst it accepts there, 24 successive-approximation scans,
/// answered in 0.64 s. `--max-pixels` is the operator's lever below that.
const MAX_SCAN_PIXELS: u64 = 1_200_000_000;

/// Whether `scans` passes over `width` x `height` pixels are within [`MAX_SCAN_PIXELS`].
fn check_scan_work(width: usize, height: usize, scans: usize) -> Result<(), DecodeError> {
    let work = (scans as u64).saturating_mul(width as u64).saturating_mul(height as u64);
    if work > MAX_SCAN_PIXELS {
        return Err(DecodeError::TooManyScans { width, height, scans });
    }
    Ok(())
}

/// Start-of-scan markers in a JPEG. Entropy-coded data stuffs every 0xFF with a 0x00, so
/// 0xFF 0xDA can only be a marker.
fn scan_count(bytes: &[u8]) -> usize {
    bytes.windows(2).filter(|pair| pair == &[0xFF, 0xDA]).count()
}

/// Whether a JPEG's frame header is SOF2 (progressive, Huffman) or SOF6/SOF10/SOF14
/// (the other progressive kinds): walks the markers up to the first frame header.
fn is_progressive_jpeg(bytes: &[u8]) -> bool {
    let mut at = 2; // after SOI
    while at + 4 <= bytes.len() {
        if bytes[at] != 0xFF {
            return false;
        }
        let marker = bytes[at + 1];
        match marker {
            0xC0..=0xCF if !matches!(marker, 0xC4 | 0xC8 | 0xCC) => return matches!(marker, 0xC2 | 0xC6 | 0xCA | 0xCE),
            0xD8 | 0x01 | 0xD0..=0xD7 => at += 2,
            _ => at += 2 + u16::from_be_bytes([bytes[at + 2], bytes[at + 3]]) as usize,
        }
    }
    false
}

/// `bytes` (JPEG or PNG) decoded to RGB8 within `limits`, a JPEG scaled down by
/// libjpeg-turbo's DCT as `scaling` allows; refused from its header when it is over them.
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
    let scans = scan_count(bytes);
    if scans > MAX_JPEG_SCANS {
        // Each scan of a progressive JPEG passes over the whole image: thousands of tiny
        // scans make a small file cost minutes of CPU (libjpeg-turbo 3's TJPARAM_SCANLIMIT;
        // the 2.1 library Debian ships has no such setting, so we count them here).
        return Err(DecodeError::Undecodable(format!("{scans} scans, more than the {MAX_JPEG_SCANS} allowed")));
    }
    check_scan_work(header.width, header.height, scans)?;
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
    let undecodable = |e: image::ImageError| DecodeError::Undecodable(e.to_string());
    let png_chunks::PngHeader { width, height, .. } = png_chunks::header(bytes)
        .ok_or_else(|| DecodeError::Undecodable("a PNG must begin with its IHDR chunk".into()))?;
    limits.check(width as usize, height as usize)?;
    // Without its colour profile (never used here): nothing the file declares is
    // inflated beyond what the limits below allow for the pixels.
    let bytes = png_chunks::without_profile(bytes);
    let mut bounded = Limits::default();
    bounded.max_image_width = Some(width);
    bounded.max_image_height = Some(height);
    // 16-bit RGBA of the declared size, with room for the decoder's own buffers.
    bounded.max_alloc = Some(u64::from(width) * u64::from(height) * 8 * 2 + (64 << 20));
    let mut reader = ImageReader::new(Cursor::new(bytes.as_ref()));
    reader.set_format(ImageFormat::Png);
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
        std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures").join(name)).unwrap()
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

    /// The review's PNG: a small image whose colour profile inflates to more than the
    /// image crate's default 512 MiB limit. Read through the decoder, its header alone
    /// inflated the profile (on the request's async task, before the budget saw it) and
    /// then failed; now the profile is never inflated and the pixels decode as without it.
    #[test]
    fn a_colour_profile_that_inflates_to_600_mib_is_never_inflated() {
        let plain = {
            let img = image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8 * 7, y as u8 * 5, 77]));
            let mut out = Vec::new();
            img.write_to(&mut Cursor::new(&mut out), ImageFormat::Png).unwrap();
            out
        };
        let bomb = super::png_chunks::tests::with_profile(&plain, 600 << 20);
        assert!(bomb.len() < 2 << 20, "{} bytes", bomb.len());
        let cost = decode_cost(&bomb).expect("the header is read from IHDR");
        assert_eq!((cost.width, cost.height), (32, 32));
        // The copy without the profile is counted too.
        assert!(cost.bytes() >= bomb.len() + 32 * 32 * 3, "{cost:?}");
        let decoded = decode_rgb(&bomb, &ANY, JpegScaling::Exact).expect("decodes without its profile");
        assert_eq!(decoded.pixels, decode_rgb(&plain, &ANY, JpegScaling::Exact).unwrap().pixels);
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
    fn each_kind_reserves_what_its_decode_holds() {
        let cost = |name: &str| decode_cost(&fixture(&format!("variants/{name}"))).expect(name).bytes_per_pixel;
        let street = decode_cost(&fixture("street_640x480_q75.jpg"));
        assert_eq!(
            street,
            Some(DecodeCost { width: 640, height: 480, bytes_per_pixel: 4 }),
            "baseline RGB JPEG: the floor"
        );
        assert_eq!(cost("cmyk.jpg"), 7, "CMYK buffer + RGB");
        assert_eq!(cost("progressive.jpg"), 9, "RGB + the coefficients");
        assert_eq!(cost("rgb16.png"), 6 + 3, "RGB16 + RGB8");
        assert_eq!(cost("grey16.png"), 2 + 3, "grey16 + RGB8");
        assert_eq!(cost("rgba.png"), 4 + 3);
        assert_eq!(cost("palette.png"), 4 + 3);
        assert!(
            !is_progressive_jpeg(&fixture("variants/cmyk.jpg"))
                && !is_progressive_jpeg(&fixture("street_640x480_q90.jpg"))
        );
        assert_eq!(decode_cost(b"GIF89a"), None);
        let progressive = fixture("variants/progressive.jpg");
        assert_eq!(scan_count(&fixture("street_640x480_q90.jpg")), 1);
        assert!((2..=MAX_JPEG_SCANS).contains(&scan_count(&progressive)), "{}", scan_count(&progressive));
        let mut many = fixture("street_640x480_q90.jpg");
        many.extend([0xFF, 0xDA].repeat(MAX_JPEG_SCANS));
        let refused = decode_rgb(&many, &ANY, JpegScaling::Exact).err().expect("refused");
        assert!(refused.to_string().contains("101 scans, more than the 100 allowed"), "{refused}");
    }

    #[test]
    fn the_work_of_a_progressive_jpeg_is_bounded_by_scans_times_pixels() {
        // A camera's progression (10-12 scans) at the 50-megapixel limit passes.
        assert!(check_scan_work(8660, 5773, 12).is_ok());
        // A phone frame may have the full hundred scans.
        assert!(check_scan_work(4000, 3000, 100).is_ok());
        // 7000 x 7000 in 99 successive-approximation scans (1.3 s measured) does not.
        let refused = check_scan_work(7000, 7000, 99).unwrap_err();
        assert!(matches!(refused, DecodeError::TooManyScans { scans: 99, .. }), "{refused}");
        assert!(refused.to_string().contains("7000x7000 in 99 scans"), "{refused}");
        assert!(check_scan_work(7000, 7000, 24).is_ok() && check_scan_work(7000, 7000, 25).is_err());
        // A header that multiplies past u64 is refused, not wrapped.
        assert!(check_scan_work(usize::MAX, usize::MAX, 2).is_err());
    }

    #[test]
    fn limits_are_checked_from_the_header() {
        let big = fixture("plaza_1280x960_q90.jpg");
        let tight = ImageLimits { max_pixels: 1280 * 960 - 1, min_side: 1 };
        assert!(matches!(decode_rgb(&big, &tight, JpegScaling::Exact), Err(DecodeError::TooManyPixels { .. })));
        let picky = ImageLimits { max_pixels: u64::MAX, min_side: 961 };
        assert!(matches!(decode_rgb(&big, &picky, JpegScaling::Exact), Err(DecodeError::TooSmall { .. })));
        assert!(ANY.check(320, 32).is_ok() && ANY.check(32, 320).is_ok(), "10:1 is allowed");
        assert!(matches!(ANY.check(32, 321), Err(DecodeError::Elongated { width: 32, height: 321 })));
        assert!(matches!(ANY.check(32, 1_400_000), Err(DecodeError::Elongated { .. })));
        assert!(matches!(decode_rgb(&[], &ANY, JpegScaling::Exact), Err(DecodeError::Empty)));
        assert!(matches!(decode_rgb(b"GIF89a....", &ANY, JpegScaling::Exact), Err(DecodeError::UnsupportedFormat)));
    }
}
