//! Pillow's bilinear resampling, bit for bit, restricted to a crop window.
//!
//! torchvision's `Resize` on a PIL image is `Image.resize(size, BILINEAR)`: an
//! antialiased convolution whose support grows with the downscale factor, with
//! coefficients in 22-bit fixed point and 8-bit intermediate rounding, horizontal
//! pass first (Pillow's `src/libImaging/Resample.c`). fast_image_resize follows the
//! same algorithm with other fixed-point precision and differed by one level on ~17%
//! of the pixels of a test frame, which moved a random model's pose by ~0.03: so the
//! reference arithmetic is reproduced here exactly. Only the pixels that survive
//! the centre crop are computed.

/// Pillow's PRECISION_BITS for 8-bit images: 32 - 8 - 2.
const PRECISION_BITS: u32 = 22;
const HALF: i32 = 1 << (PRECISION_BITS - 1);

/// Per output pixel: the first source index, the tap count, and fixed-point weights.
struct Coefficients {
    starts: Vec<usize>,
    lengths: Vec<usize>,
    weights: Vec<i32>,
    taps: usize,
}

fn bilinear(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 {
        1.0 - x
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` + `normalize_coeffs_8bpc` for the box [0, in_size].
fn coefficients(in_size: usize, out_size: usize) -> Coefficients {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = filterscale; // the bilinear filter's support is 1
    let taps = support.ceil() as usize * 2 + 1;
    let mut c =
        Coefficients { starts: vec![0; out_size], lengths: vec![0; out_size], weights: vec![0; out_size * taps], taps };
    let mut k = vec![0f64; taps];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) cast truncates toward zero, as `as` does.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let len = xmax - xmin;
        let mut total = 0.0;
        for (x, w) in k.iter_mut().enumerate().take(len) {
            *w = bilinear((x as f64 + xmin as f64 - center + 0.5) * ss);
            total += *w;
        }
        for (out, &raw) in c.weights[xx * taps..][..len].iter_mut().zip(&k) {
            let w = if total != 0.0 { raw / total } else { raw };
            let fixed = w * f64::from(1u32 << PRECISION_BITS);
            *out = if w < 0.0 { (-0.5 + fixed) as i32 } else { (0.5 + fixed) as i32 };
        }
        c.starts[xx] = xmin;
        c.lengths[xx] = len;
    }
    c
}

#[inline]
fn clip8(v: i32) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// A packed RGB8 image.
pub struct Rgb<'a> {
    /// Pixels across.
    pub width: usize,
    /// Pixels down.
    pub height: usize,
    /// `width` x `height` x 3 bytes, row after row.
    pub pixels: &'a [u8],
}

/// The window [left, left + crop_w) x [top, top + crop_h) of `src` resized to
/// `out_w` x `out_h`, as packed RGB8, exactly as Pillow computes the full resize.
pub(crate) fn resize_crop(
    src: &Rgb<'_>,
    out_w: usize,
    out_h: usize,
    left: usize,
    top: usize,
    crop_w: usize,
    crop_h: usize,
) -> Vec<u8> {
    assert!(left + crop_w <= out_w && top + crop_h <= out_h);
    assert_eq!(src.pixels.len(), src.width * src.height * 3);
    let need_horizontal = out_w != src.width;
    let need_vertical = out_h != src.height;

    // Source rows the vertical pass reads for the cropped output rows.
    let vertical = need_vertical.then(|| coefficients(src.height, out_h));
    let (row_first, row_last) = match &vertical {
        Some(v) => (v.starts[top], v.starts[top + crop_h - 1] + v.lengths[top + crop_h - 1]),
        None => (top, top + crop_h),
    };

    // Horizontal pass over those rows, cropped columns only.
    let rows = row_last - row_first;
    let mut temp = vec![0u8; rows * crop_w * 3];
    if need_horizontal {
        let h = coefficients(src.width, out_w);
        for (r, out_row) in temp.chunks_exact_mut(crop_w * 3).enumerate() {
            let in_row = &src.pixels[(row_first + r) * src.width * 3..][..src.width * 3];
            for (i, out_px) in out_row.chunks_exact_mut(3).enumerate() {
                let xx = left + i;
                let (start, len) = (h.starts[xx], h.lengths[xx]);
                let k = &h.weights[xx * h.taps..][..len];
                let taps = &in_row[start * 3..(start + len) * 3];
                let (mut r0, mut g0, mut b0) = (HALF, HALF, HALF);
                for (px, &w) in taps.chunks_exact(3).zip(k) {
                    r0 += i32::from(px[0]) * w;
                    g0 += i32::from(px[1]) * w;
                    b0 += i32::from(px[2]) * w;
                }
                out_px.copy_from_slice(&[clip8(r0), clip8(g0), clip8(b0)]);
            }
        }
    } else {
        for (r, out_row) in temp.chunks_exact_mut(crop_w * 3).enumerate() {
            out_row.copy_from_slice(&src.pixels[((row_first + r) * src.width + left) * 3..][..crop_w * 3]);
        }
    }

    let Some(v) = vertical else { return temp };
    // Vertical pass: accumulate whole rows at a time, so the inner loop runs over
    // contiguous bytes.
    let stride = crop_w * 3;
    let mut out = vec![0u8; crop_h * stride];
    let mut acc = vec![0i32; stride];
    for (j, out_row) in out.chunks_exact_mut(stride).enumerate() {
        let yy = top + j;
        let (start, len) = (v.starts[yy], v.lengths[yy]);
        acc.fill(HALF);
        for (t, &w) in v.weights[yy * v.taps..][..len].iter().enumerate() {
            let in_row = &temp[(start + t - row_first) * stride..][..stride];
            for (a, &p) in acc.iter_mut().zip(in_row) {
                *a += i32::from(p) * w;
            }
        }
        for (o, &a) in out_row.iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_in_fixed_point() {
        for (n_in, n_out) in [(1280, 341), (960, 256), (640, 341), (100, 256), (257, 256)] {
            let c = coefficients(n_in, n_out);
            for xx in 0..n_out {
                let sum: i32 = c.weights[xx * c.taps..][..c.lengths[xx]].iter().sum();
                assert!((sum - (1 << PRECISION_BITS)).abs() <= c.taps as i32, "{n_in}->{n_out} at {xx}: {sum}");
            }
        }
    }

    #[test]
    fn identity_size_is_a_copy_and_flat_stays_flat() {
        let pixels: Vec<u8> = (0..8 * 6 * 3).map(|i| (i * 7 % 251) as u8).collect();
        let src = Rgb { width: 8, height: 6, pixels: &pixels };
        assert_eq!(resize_crop(&src, 8, 6, 0, 0, 8, 6), pixels);
        let flat = vec![77u8; 50 * 40 * 3];
        let src = Rgb { width: 50, height: 40, pixels: &flat };
        assert!(resize_crop(&src, 23, 17, 3, 2, 16, 12).iter().all(|&p| p == 77));
    }

    #[test]
    fn crop_window_equals_the_crop_of_the_full_resize() {
        let pixels: Vec<u8> = (0..97 * 61 * 3).map(|i| ((i * 31 + i / 7) % 256) as u8).collect();
        let src = Rgb { width: 97, height: 61, pixels: &pixels };
        let full = resize_crop(&src, 40, 25, 0, 0, 40, 25);
        let part = resize_crop(&src, 40, 25, 7, 4, 20, 15);
        for y in 0..15 {
            assert_eq!(&part[y * 60..][..60], &full[((y + 4) * 40 + 7) * 3..][..60]);
        }
    }
}
