//! A PNG's chunk structure, read without decoding anything: its header (IHDR, at its
//! fixed place after the signature) and a copy of the file without its colour profile.
//!
//! Why: an `iCCP` chunk is a zlib stream the decoder inflates while it reads the header,
//! and a few hundred kB of it can declare hundreds of MiB (a 32 x 32 image whose profile
//! is 400 MiB of zeros). Relocalization never uses the profile, so the dimensions come
//! from IHDR directly (no inflation on the request's async task, before the budget has
//! seen the image), and the decoder gets the file without its `iCCP`.

use std::borrow::Cow;

const SIGNATURE: &[u8; 8] = b"\x89PNG\r\n\x1a\n";

/// IHDR's fields the service needs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PngHeader {
    pub width: u32,
    pub height: u32,
    pub bit_depth: u8,
    pub color_type: u8,
}

/// The header of a PNG, when the file starts with the signature and an IHDR chunk.
pub(crate) fn header(bytes: &[u8]) -> Option<PngHeader> {
    if bytes.len() < 33 || &bytes[..8] != SIGNATURE || &bytes[8..16] != b"\x00\x00\x00\x0dIHDR" {
        return None;
    }
    let be = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
    Some(PngHeader { width: be(16), height: be(20), bit_depth: bytes[24], color_type: bytes[25] })
}

/// The chunks before the image data: (offset, type, total length with its length,
/// type and CRC fields). Stops at IDAT, IEND or a chunk that runs past the file.
fn leading_chunks(bytes: &[u8]) -> impl Iterator<Item = (usize, [u8; 4], usize)> + '_ {
    let mut at = SIGNATURE.len();
    std::iter::from_fn(move || {
        let head = bytes.get(at..at.checked_add(8)?)?;
        let len = u32::from_be_bytes(head[..4].try_into().expect("4 bytes")) as usize;
        let kind: [u8; 4] = head[4..8].try_into().expect("4 bytes");
        if &kind == b"IDAT" || &kind == b"IEND" {
            return None;
        }
        let total = len.checked_add(12)?;
        let end = at.checked_add(total).filter(|end| *end <= bytes.len())?;
        let chunk = (at, kind, total);
        at = end;
        Some(chunk)
    })
}

/// Whether the PNG carries a colour profile (an `iCCP` chunk before its image data).
pub(crate) fn has_profile(bytes: &[u8]) -> bool {
    leading_chunks(bytes).any(|(_, kind, _)| &kind == b"iCCP")
}

/// Whether the PNG has a transparency chunk (`tRNS`, before its pixel data): the
/// decoder then adds an alpha channel to grey and RGB images.
pub(crate) fn has_transparency(bytes: &[u8]) -> bool {
    leading_chunks(bytes).any(|(_, kind, _)| &kind == b"tRNS")
}

/// The PNG without its `iCCP` chunks (borrowed as it is when it has none). Every other
/// byte is kept, so the pixels decode the same.
pub(crate) fn without_profile(bytes: &[u8]) -> Cow<'_, [u8]> {
    let profiles: Vec<(usize, usize)> =
        leading_chunks(bytes).filter(|(_, kind, _)| kind == b"iCCP").map(|(at, _, total)| (at, total)).collect();
    if profiles.is_empty() {
        return Cow::Borrowed(bytes);
    }
    let dropped: usize = profiles.iter().map(|(_, total)| total).sum();
    let mut out = Vec::with_capacity(bytes.len() - dropped);
    let mut from = 0;
    for (at, total) in profiles {
        out.extend_from_slice(&bytes[from..at]);
        from = at + total;
    }
    out.extend_from_slice(&bytes[from..]);
    Cow::Owned(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        let mut crc_input = kind.to_vec();
        crc_input.extend_from_slice(data);
        out.extend_from_slice(&crc32(&crc_input).to_be_bytes());
        out
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in data {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 != 0 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
            }
        }
        !crc
    }

    /// `png` with an `iCCP` chunk inserted after IHDR whose profile is `profile_bytes`
    /// zeros, zlib-compressed (a few hundred bytes per MiB).
    pub(crate) fn with_profile(png: &[u8], profile_bytes: usize) -> Vec<u8> {
        use std::io::Write as _;
        let mut zlib = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
        let zeros = vec![0u8; 1 << 20];
        let mut left = profile_bytes;
        while left > 0 {
            let n = left.min(zeros.len());
            zlib.write_all(&zeros[..n]).unwrap();
            left -= n;
        }
        let mut data = b"profile\0\0".to_vec(); // name, NUL, compression method 0
        data.extend_from_slice(&zlib.finish().unwrap());
        let ihdr_end = 8 + 25;
        let mut out = png[..ihdr_end].to_vec();
        out.extend_from_slice(&chunk(b"iCCP", &data));
        out.extend_from_slice(&png[ihdr_end..]);
        out
    }

    /// `png` with a `tRNS` chunk after IHDR: for RGB8, the colour `[r, g, b]` is transparent.
    pub(crate) fn with_transparency(png: &[u8], colour: [u16; 3]) -> Vec<u8> {
        let ihdr_end = 8 + 25;
        let data: Vec<u8> = colour.iter().flat_map(|c| c.to_be_bytes()).collect();
        let mut out = png[..ihdr_end].to_vec();
        out.extend_from_slice(&chunk(b"tRNS", &data));
        out.extend_from_slice(&png[ihdr_end..]);
        out
    }

    #[test]
    fn an_rgb_png_with_a_transparent_colour_decodes_with_alpha_and_is_counted_so() {
        let png = with_transparency(&small_png(), [0, 0, 100]);
        assert!(has_transparency(&png) && !has_transparency(&small_png()));
        let decoded = image::load_from_memory(&png).unwrap();
        assert_eq!(decoded.color(), image::ColorType::Rgba8, "the decoder adds alpha");
        // RGBA8 decoded, then the RGB8 copy: 7 bytes a pixel, where RGB8 alone is 4 (the floor).
        assert_eq!(crate::decode::decode_cost(&png).unwrap().bytes_per_pixel, 4 + 3);
        assert_eq!(crate::decode::decode_cost(&small_png()).unwrap().bytes_per_pixel, 4);
    }

    fn small_png() -> Vec<u8> {
        let img = image::RgbImage::from_fn(32, 24, |x, y| image::Rgb([x as u8 * 7, y as u8 * 9, 100]));
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
        out
    }

    #[test]
    fn the_header_is_read_from_ihdr_and_a_profile_is_cut_out_byte_for_byte() {
        let plain = small_png();
        assert_eq!(header(&plain), Some(PngHeader { width: 32, height: 24, bit_depth: 8, color_type: 2 }));
        assert!(!has_profile(&plain));
        assert!(matches!(without_profile(&plain), Cow::Borrowed(_)));
        let profiled = with_profile(&plain, 4 << 20);
        assert!(has_profile(&profiled) && profiled.len() > plain.len());
        assert_eq!(header(&profiled), header(&plain));
        assert_eq!(without_profile(&profiled).as_ref(), plain.as_slice());
        assert_eq!(header(b"\x89PNG\r\n\x1a\n short"), None);
        assert_eq!(header(b"GIF89a................................"), None);
    }

    #[test]
    fn a_chunk_that_claims_more_than_the_file_ends_the_walk() {
        let plain = small_png();
        let mut lying = plain[..33].to_vec();
        lying.extend_from_slice(&u32::MAX.to_be_bytes());
        lying.extend_from_slice(b"iCCP");
        assert!(!has_profile(&lying));
        assert_eq!(without_profile(&lying).as_ref(), lying.as_slice());
    }
}
