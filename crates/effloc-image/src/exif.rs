//! EXIF orientation: read from a JPEG's APP1 segment or a PNG's eXIf chunk, and
//! applied to decoded pixels as Pillow's `ImageOps.exif_transpose` does. The
//! reference preprocessing ignores it (torchvision never looks), so the service does
//! too unless `--exif-orientation apply` asks.

use crate::decode::RgbImage;

/// The EXIF orientation tag's value (1-8): how to turn the stored pixels to view them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Orientation(u16);

/// The orientation of `bytes` (a JPEG or PNG), if it has one other than 1.
pub fn orientation(bytes: &[u8]) -> Option<Orientation> {
    let tiff = if bytes.starts_with(&[0xFF, 0xD8]) { jpeg_exif(bytes)? } else { png_exif(bytes)? };
    tiff_orientation(tiff).filter(|o| (2..=8).contains(&o.0))
}

/// The TIFF block of the first APP1 "Exif" segment, before the image data.
fn jpeg_exif(bytes: &[u8]) -> Option<&[u8]> {
    let mut at = 2;
    while at + 4 <= bytes.len() && bytes[at] == 0xFF {
        let marker = bytes[at + 1];
        if marker == 0xDA || marker == 0xD9 {
            return None; // start of scan: no EXIF before the pixels
        }
        let len = usize::from(u16::from_be_bytes([bytes[at + 2], bytes[at + 3]]));
        let segment = bytes.get(at + 4..at + 2 + len)?;
        if marker == 0xE1 && segment.starts_with(b"Exif\0\0") {
            return Some(&segment[6..]);
        }
        at += 2 + len;
    }
    None
}

/// The eXIf chunk's TIFF block.
fn png_exif(bytes: &[u8]) -> Option<&[u8]> {
    let mut at = 8;
    while at + 8 <= bytes.len() {
        let len = u32::from_be_bytes(bytes[at..at + 4].try_into().ok()?) as usize;
        let kind = &bytes[at + 4..at + 8];
        let data = bytes.get(at + 8..at.checked_add(8 + len)?)?;
        match kind {
            b"eXIf" => return Some(data),
            b"IDAT" | b"IEND" => return None,
            _ => at += 12 + len,
        }
    }
    None
}

/// Tag 0x0112 of IFD0.
fn tiff_orientation(tiff: &[u8]) -> Option<Orientation> {
    let big_endian = match tiff.get(..2)? {
        b"MM" => true,
        b"II" => false,
        _ => return None,
    };
    let u16_at = |at: usize| -> Option<u16> {
        let b: [u8; 2] = tiff.get(at..at + 2)?.try_into().ok()?;
        Some(if big_endian { u16::from_be_bytes(b) } else { u16::from_le_bytes(b) })
    };
    let u32_at = |at: usize| -> Option<u32> {
        let b: [u8; 4] = tiff.get(at..at + 4)?.try_into().ok()?;
        Some(if big_endian { u32::from_be_bytes(b) } else { u32::from_le_bytes(b) })
    };
    let ifd = u32_at(4)? as usize;
    let entries = usize::from(u16_at(ifd)?);
    (0..entries).find_map(|i| {
        let entry = ifd + 2 + 12 * i;
        // SHORT (type 3), one value, stored in the entry itself.
        (u16_at(entry)? == 0x0112 && u16_at(entry + 2)? == 3).then(|| u16_at(entry + 8).map(Orientation))?
    })
}

/// The pixels turned upright: Pillow's exif_transpose for each orientation.
pub fn apply(image: RgbImage, orientation: Orientation) -> RgbImage {
    let (w, h) = (image.width, image.height);
    let swapped = orientation.0 >= 5;
    let (out_w, out_h) = if swapped { (h, w) } else { (w, h) };
    // For each output pixel (x, y), the source pixel it shows.
    let source = |x: usize, y: usize| -> (usize, usize) {
        match orientation.0 {
            2 => (w - 1 - x, y),         // FLIP_LEFT_RIGHT
            3 => (w - 1 - x, h - 1 - y), // ROTATE_180
            4 => (x, h - 1 - y),         // FLIP_TOP_BOTTOM
            5 => (y, x),                 // TRANSPOSE
            6 => (y, h - 1 - x),         // ROTATE_270 (90 degrees clockwise)
            7 => (w - 1 - y, h - 1 - x), // TRANSVERSE
            8 => (w - 1 - y, x),         // ROTATE_90 (90 degrees counter-clockwise)
            _ => (x, y),
        }
    };
    let mut pixels = vec![0u8; image.pixels.len()];
    for y in 0..out_h {
        for x in 0..out_w {
            let (sx, sy) = source(x, y);
            let (from, to) = (3 * (sy * w + sx), 3 * (y * out_w + x));
            pixels[to..to + 3].copy_from_slice(&image.pixels[from..from + 3]);
        }
    }
    RgbImage { width: out_w, height: out_h, pixels }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3x2 image whose pixel values are 1..6 in reading order (one channel shown).
    fn numbered() -> RgbImage {
        RgbImage { width: 3, height: 2, pixels: (1..=6).flat_map(|v| [v, v, v]).collect() }
    }

    fn values(image: &RgbImage) -> Vec<u8> {
        image.pixels.chunks(3).map(|p| p[0]).collect()
    }

    #[test]
    fn each_orientation_turns_the_pixels_as_pillow_does() {
        // 1 2 3      PIL.ImageOps.exif_transpose of this image, per orientation:
        // 4 5 6
        let cases: [(u16, (usize, usize), [u8; 6]); 7] = [
            (2, (3, 2), [3, 2, 1, 6, 5, 4]),
            (3, (3, 2), [6, 5, 4, 3, 2, 1]),
            (4, (3, 2), [4, 5, 6, 1, 2, 3]),
            (5, (2, 3), [1, 4, 2, 5, 3, 6]),
            (6, (2, 3), [4, 1, 5, 2, 6, 3]),
            (7, (2, 3), [6, 3, 5, 2, 4, 1]),
            (8, (2, 3), [3, 6, 2, 5, 1, 4]),
        ];
        for (o, size, expected) in cases {
            let turned = apply(numbered(), Orientation(o));
            assert_eq!(((turned.width, turned.height), values(&turned)), (size, expected.to_vec()), "orientation {o}");
        }
    }

    #[test]
    fn orientation_is_read_from_either_byte_order() {
        for (order, entry) in
            [(b"II", [0x12, 0x01, 3, 0, 1, 0, 0, 0, 6, 0, 0, 0]), (b"MM", [0x01, 0x12, 0, 3, 0, 0, 0, 1, 0, 6, 0, 0])]
        {
            let mut tiff = order.to_vec();
            tiff.extend_from_slice(if order == b"II" { &[42, 0, 8, 0, 0, 0] } else { &[0, 42, 0, 0, 0, 8] });
            tiff.extend_from_slice(if order == b"II" { &[1, 0] } else { &[0, 1] });
            tiff.extend_from_slice(&entry);
            assert_eq!(tiff_orientation(&tiff), Some(Orientation(6)));
        }
        assert_eq!(orientation(b"\xFF\xD8\xFF\xDA\x00\x02"), None);
        assert_eq!(orientation(b"not an image"), None);
    }
}
