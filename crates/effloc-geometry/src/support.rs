//! How a pose's inliers are laid out in the scene: a pose supported by one plane
//! alone (a picture that hangs in this scene and in another, seen from elsewhere)
//! is as consistent as a right one, but its 3D points all lie on that plane, where a
//! view of the scene's own room sees walls, floor and furniture at once.

/// The largest share of `points` (the inliers' 3D points, metres) lying within
/// `tolerance_m` of one plane, found by a fixed-seed RANSAC over point triples (the
/// same inliers give the same share). `None` with fewer than 4 points.
pub fn best_plane_share(points: &[[f32; 3]], tolerance_m: f64, iterations: usize) -> Option<f64> {
    let n = points.len();
    if n < 4 {
        return None;
    }
    let p: Vec<[f64; 3]> = points.iter().map(|q| q.map(f64::from)).collect();
    let mut rng = SplitMix64(0x05ee_d0f9_1a4e);
    let mut best = 0usize;
    for _ in 0..iterations {
        let (a, b, c) = (rng.below(n), rng.below(n), rng.below(n));
        let Some((normal, offset)) = plane_through(p[a], p[b], p[c]) else { continue };
        let on = p.iter().filter(|x| (dot(normal, **x) - offset).abs() <= tolerance_m).count();
        best = best.max(on);
        if best == n {
            break;
        }
    }
    // Any three of the (at least four) points span a plane of their own.
    Some(best.max(3) as f64 / n as f64)
}

/// The share of a `columns` x `rows` grid over a `width` x `height` image whose cells
/// hold at least one of `pixels` (the inliers' keypoints): a pose seen through one
/// picture has its support in one part of the image.
pub fn image_coverage(pixels: &[[f32; 2]], width: u32, height: u32, columns: usize, rows: usize) -> f64 {
    if width == 0 || height == 0 || columns == 0 || rows == 0 {
        return 0.0;
    }
    let mut seen = vec![false; columns * rows];
    for [u, v] in pixels {
        let c = ((f64::from(*u) + 0.5) / f64::from(width) * columns as f64).floor();
        let r = ((f64::from(*v) + 0.5) / f64::from(height) * rows as f64).floor();
        if (0.0..columns as f64).contains(&c) && (0.0..rows as f64).contains(&r) {
            seen[r as usize * columns + c as usize] = true;
        }
    }
    seen.iter().filter(|&&s| s).count() as f64 / seen.len() as f64
}

/// The unit normal and offset of the plane through three points; `None` when they
/// are (nearly) on one line or repeated.
fn plane_through(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> Option<([f64; 3], f64)> {
    let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let v = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
    let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
    let norm = dot(n, n).sqrt();
    // Twice the triangle's area under 1e-6 m^2: points a millimetre apart, or in a
    // line, fix no plane.
    if norm < 1e-6 {
        return None;
    }
    let n = n.map(|x| x / norm);
    Some((n, dot(n, a)))
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// A small deterministic generator (SplitMix64): the samples need no quality beyond
/// covering the triples, and a fixed sequence keeps every answer reproducible.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(z: impl Fn(f32, f32) -> f32) -> Vec<[f32; 3]> {
        let mut points = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                let (x, y) = (i as f32 * 0.1, j as f32 * 0.1);
                points.push([x, y, z(x, y)]);
            }
        }
        points
    }

    #[test]
    fn a_picture_is_one_plane_and_a_corner_is_not() {
        let picture = grid(|x, y| 2.0 + 0.3 * x - 0.1 * y);
        assert_eq!(best_plane_share(&picture, 0.02, 200), Some(1.0));
        // A wall and the floor meeting at a corner, half the points on each.
        let mut corner = grid(|_, _| 3.0);
        corner.extend(grid(|x, _| 3.0 - x - 0.1).into_iter().map(|[x, y, z]| [x, 0.0 - y, z]));
        let share = best_plane_share(&corner, 0.02, 200).unwrap();
        assert!((0.45..=0.6).contains(&share), "{share}");
    }

    #[test]
    fn coverage_counts_the_grid_cells_that_hold_a_point() {
        // A picture in the top-left quarter of a 640 x 480 image: 4 x 3 of 8 x 6 cells.
        let picture: Vec<[f32; 2]> =
            (0..40).flat_map(|i| (0..30).map(move |j| [i as f32 * 8.0, j as f32 * 8.0])).collect();
        assert_eq!(image_coverage(&picture, 640, 480, 8, 6), 12.0 / 48.0);
        let everywhere: Vec<[f32; 2]> =
            (0..64).flat_map(|i| (0..48).map(move |j| [i as f32 * 10.0 + 5.0, j as f32 * 10.0 + 5.0])).collect();
        assert_eq!(image_coverage(&everywhere, 640, 480, 8, 6), 1.0);
        assert_eq!(image_coverage(&[[-3.0, 10.0], [700.0, 10.0]], 640, 480, 8, 6), 0.0, "outside the image");
        assert_eq!(image_coverage(&[], 640, 480, 8, 6), 0.0);
    }

    #[test]
    fn the_share_is_reproducible_and_needs_four_points() {
        let bumpy = grid(|x, y| ((x * 7.0).sin() + (y * 5.0).cos()) * 0.3);
        assert_eq!(best_plane_share(&bumpy, 0.02, 100), best_plane_share(&bumpy, 0.02, 100));
        assert!(best_plane_share(&bumpy, 0.02, 100).unwrap() < 0.5);
        assert_eq!(best_plane_share(&bumpy[..3], 0.02, 100), None);
    }
}
