//! The camera pose from 2D-3D correspondences: P3P (AP3P) hypotheses inside RANSAC
//! with a fixed seed (the same frame gives the same pose), from kornia-rs, then a
//! Levenberg-Marquardt refinement of the Huber-weighted reprojection error over the
//! inliers (here: 6 parameters, analytic Jacobians). Poses come back camera-to-world, as the service answers them.

use kornia_3d::pnp::{solve_pnp_ransac, PnPMethod, RansacParams};
use kornia_algebra::{Mat3AF32, Vec2F32, Vec3AF32};

use super::camera::Intrinsics;
use super::rotation::{self, Matrix};

/// The robust PnP's settings (P3P in RANSAC, then LM on the inliers).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PnpParams {
    /// Reprojection error (pixels) under which a correspondence is an inlier.
    pub threshold_px: f32,
    /// RANSAC's most hypotheses.
    pub max_iterations: usize,
    /// RANSAC stops once this sure it has seen an all-inlier sample.
    pub confidence: f32,
    /// Its sampling's seed (the same frame, the same pose).
    pub seed: u64,
}

impl Default for PnpParams {
    fn default() -> Self {
        PnpParams { threshold_px: 4.0, max_iterations: 1000, confidence: 0.999, seed: 0 }
    }
}

/// A solved pose and the support it has.
#[derive(Debug, Clone, PartialEq)]
pub struct Solved {
    /// Camera centre in scene coordinates.
    pub position: [f64; 3],
    /// Camera-to-world rotation, w-first, w >= 0.
    pub orientation: [f64; 4],
    /// Indices of the correspondences within the threshold at the final pose.
    pub inliers: Vec<usize>,
    /// Root-mean-square reprojection error of the inliers, pixels.
    pub rmse_px: f64,
    /// How far the inliers let the pose move (one standard deviation).
    pub uncertainty: Option<Uncertainty>,
    /// The focal length the inliers ask for, over the one given (1: the camera agrees).
    pub focal_ratio: Option<f64>,
}

/// One standard deviation of a solved pose, from its inliers' geometry and residuals.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Uncertainty {
    /// Of the camera centre (the root of the covariance's trace), metres.
    pub position_m: f64,
    /// Of the rotation, degrees.
    pub rotation_deg: f64,
}

/// Why PnP found no pose.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PnpError {
    /// Under four correspondences.
    #[error("{0} correspondences, PnP needs at least 4")]
    TooFew(usize),
    /// The solver's own failure.
    #[error("no pose: {0}")]
    Solver(String),
}

fn intrinsics_matrix(k: &Intrinsics) -> Mat3AF32 {
    // Column-major: columns (fx, 0, 0), (0, fy, 0), (cx, cy, 1).
    Mat3AF32::from_cols_array(&[k.fx as f32, 0.0, 0.0, 0.0, k.fy as f32, 0.0, k.cx as f32, k.cy as f32, 1.0])
}

fn world_to_camera_rows(m: &Mat3AF32) -> Matrix {
    let c = m.0.to_cols_array();
    std::array::from_fn(|i| std::array::from_fn(|j| f64::from(c[3 * j + i])))
}

/// Pixel error of every correspondence at (R, t) world-to-camera; infinite behind the camera.
fn reprojection_errors(points: &[[f32; 3]], pixels: &[[f32; 2]], k: &Intrinsics, r: &Matrix, t: [f64; 3]) -> Vec<f64> {
    points
        .iter()
        .zip(pixels)
        .map(|(p, uv)| {
            let c = rotation::apply(r, p.map(f64::from));
            let c = [c[0] + t[0], c[1] + t[1], c[2] + t[2]];
            match k.project(c) {
                Some(proj) => ((proj[0] - f64::from(uv[0])).powi(2) + (proj[1] - f64::from(uv[1])).powi(2)).sqrt(),
                None => f64::INFINITY,
            }
        })
        .collect()
}

/// The pose of the camera that saw scene `points` at `pixels`.
pub fn solve(points: &[[f32; 3]], pixels: &[[f32; 2]], k: &Intrinsics, params: &PnpParams) -> Result<Solved, PnpError> {
    if points.len() < 4 || points.len() != pixels.len() {
        return Err(PnpError::TooFew(points.len().min(pixels.len())));
    }
    let world: Vec<Vec3AF32> = points.iter().map(|p| Vec3AF32::new(p[0], p[1], p[2])).collect();
    let image: Vec<Vec2F32> = pixels.iter().map(|p| Vec2F32::new(p[0], p[1])).collect();
    let kk = intrinsics_matrix(k);
    // No refit inside RANSAC (kornia's EPnP refit and factor-graph LM cost ~60 ms on
    // a thousand inliers): the Gauss-Newton below refines the minimal-sample pose in
    // well under a millisecond.
    let ransac = RansacParams {
        max_iterations: params.max_iterations,
        reproj_threshold_px: params.threshold_px,
        confidence: params.confidence,
        random_seed: Some(params.seed),
        refine: false,
        sprt: None,
    };
    let found = solve_pnp_ransac(&world, &image, &kk, None, PnPMethod::AP3PDefault, &ransac)
        .map_err(|e| PnpError::Solver(e.to_string()))?;
    let mut r = world_to_camera_rows(&found.pose.rotation);
    let mut t = found.pose.translation.to_array().map(f64::from);
    let threshold = f64::from(params.threshold_px);
    let mut inliers = found.inliers.clone();
    // Refine on the inliers, re-select them at the refined pose, refine once more.
    for _ in 0..2 {
        (r, t) = refine_gauss_newton(points, pixels, &inliers, k, r, t, threshold);
        let errors = reprojection_errors(points, pixels, k, &r, t);
        inliers = (0..errors.len()).filter(|&i| errors[i] <= threshold).collect();
        if inliers.len() < 4 {
            break;
        }
    }
    let errors = reprojection_errors(points, pixels, k, &r, t);
    let rmse_px = if inliers.is_empty() {
        f64::INFINITY
    } else {
        (inliers.iter().map(|&i| errors[i] * errors[i]).sum::<f64>() / inliers.len() as f64).sqrt()
    };
    // Camera-to-world: R^T, and the centre -R^T t.
    let uncertainty = uncertainty(points, pixels, &inliers, k, &r, t);
    let focal_ratio = focal_ratio(points, pixels, &inliers, k, r, t);
    let rt = rotation::transpose(&r);
    let c = rotation::apply(&rt, t);
    Ok(Solved {
        position: [-c[0], -c[1], -c[2]],
        orientation: rotation::quaternion_from_matrix(&rt),
        inliers,
        rmse_px,
        uncertainty,
        focal_ratio,
    })
}

/// Levenberg-Marquardt on the reprojection error of `inliers`, Huber-weighted at
/// `huber_px`, over the world-to-camera pose (R, t), perturbed on the left:
/// X_c' = exp(w) X_c + v. Returns the pose it converged to (or the start, if no step
/// lowered the cost).
fn refine_gauss_newton(
    points: &[[f32; 3]],
    pixels: &[[f32; 2]],
    inliers: &[usize],
    k: &Intrinsics,
    mut r: Matrix,
    mut t: [f64; 3],
    huber_px: f64,
) -> (Matrix, [f64; 3]) {
    if inliers.len() < 4 {
        return (r, t);
    }
    let cost = |r: &Matrix, t: [f64; 3]| -> f64 {
        inliers
            .iter()
            .map(|&i| match residual(points[i], pixels[i], k, r, t) {
                Some((e, _)) => huber(e[0].hypot(e[1]), huber_px),
                None => huber(1e3, huber_px),
            })
            .sum()
    };
    let mut current = cost(&r, t);
    let mut lambda = 1e-3;
    for _ in 0..20 {
        let mut h = [[0.0f64; 6]; 6];
        let mut g = [0.0f64; 6];
        for &i in inliers {
            let Some((e, c)) = residual(points[i], pixels[i], k, &r, t) else { continue };
            let norm = e[0].hypot(e[1]);
            let w = if norm <= huber_px { 1.0 } else { huber_px / norm };
            let j = jacobian(k, c);
            for a in 0..6 {
                g[a] += w * (j[0][a] * e[0] + j[1][a] * e[1]);
                for b in 0..6 {
                    h[a][b] += w * (j[0][a] * j[0][b] + j[1][a] * j[1][b]);
                }
            }
        }
        let mut improved = false;
        for _ in 0..5 {
            let mut damped = h;
            for (a, row) in damped.iter_mut().enumerate() {
                row[a] += lambda * h[a][a].max(1e-9);
            }
            let Some(step) = solve_linear(damped, g.map(|v| -v)) else { break };
            let exp = so3_exp([step[0], step[1], step[2]]);
            let r_new = multiply(&exp, &r);
            let t_rot = rotation::apply(&exp, t);
            let t_new = [t_rot[0] + step[3], t_rot[1] + step[4], t_rot[2] + step[5]];
            let candidate = cost(&r_new, t_new);
            if candidate < current {
                let small = step.iter().map(|v| v * v).sum::<f64>() < 1e-16;
                (r, t, current) = (r_new, t_new, candidate);
                lambda = (lambda * 0.3).max(1e-9);
                improved = !small;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (r, t)
}

/// Reprojection error (projected - observed) and the point in camera coordinates.
/// d(pixel) / d(ω, δt) of a point at `c` in the camera, for the left perturbation
/// X_c' = exp(ω) X_c + δt: d(u, v)/d(X_c) times dX_c/d(ω, δt) = [-[X_c]x | I].
fn jacobian(k: &Intrinsics, c: [f64; 3]) -> [[f64; 6]; 2] {
    let (x, y, z) = (c[0], c[1], c[2]);
    let iz = 1.0 / z;
    let jp = [[k.fx * iz, 0.0, -k.fx * x * iz * iz], [0.0, k.fy * iz, -k.fy * y * iz * iz]];
    let skew = [[0.0, z, -y], [-z, 0.0, x], [y, -x, 0.0]]; // -[X_c]x
    let mut j = [[0.0f64; 6]; 2];
    for row in 0..2 {
        for col in 0..3 {
            j[row][col] = (0..3).map(|m| jp[row][m] * skew[m][col]).sum();
            j[row][col + 3] = jp[row][col];
        }
    }
    j
}

/// The pose's standard deviations from its inliers, by first-order propagation:
/// Σ = σ² (JᵀJ)⁻¹, σ² the residuals' variance over 2n - 6 degrees of freedom. To first
/// order the camera centre -Rᵀt moves by -Rᵀ δt whatever ω, so its deviation is δt's.
/// `None` when the inliers do not constrain the pose (fewer than 4, or degenerate).
fn uncertainty(
    points: &[[f32; 3]],
    pixels: &[[f32; 2]],
    inliers: &[usize],
    k: &Intrinsics,
    r: &Matrix,
    t: [f64; 3],
) -> Option<Uncertainty> {
    if inliers.len() < 4 {
        return None;
    }
    let mut h = [[0.0f64; 6]; 6];
    let mut squared = 0.0;
    for &i in inliers {
        let (e, c) = residual(points[i], pixels[i], k, r, t)?;
        squared += e[0] * e[0] + e[1] * e[1];
        let j = jacobian(k, c);
        for a in 0..6 {
            for b in 0..6 {
                h[a][b] += j[0][a] * j[0][b] + j[1][a] * j[1][b];
            }
        }
    }
    let variance = squared / (2 * inliers.len() - 6) as f64;
    let mut diagonal = [0.0; 6];
    for (a, d) in diagonal.iter_mut().enumerate() {
        let mut unit = [0.0; 6];
        unit[a] = 1.0;
        *d = solve_linear(h, unit)?[a] * variance;
    }
    let position_m = (diagonal[3] + diagonal[4] + diagonal[5]).sqrt();
    let rotation_deg = (diagonal[0] + diagonal[1] + diagonal[2]).sqrt().to_degrees();
    (position_m.is_finite() && rotation_deg.is_finite()).then_some(Uncertainty { position_m, rotation_deg })
}

fn residual(p: [f32; 3], uv: [f32; 2], k: &Intrinsics, r: &Matrix, t: [f64; 3]) -> Option<([f64; 2], [f64; 3])> {
    let c = rotation::apply(r, p.map(f64::from));
    let c = [c[0] + t[0], c[1] + t[1], c[2] + t[2]];
    let proj = k.project(c)?;
    Some(([proj[0] - f64::from(uv[0]), proj[1] - f64::from(uv[1])], c))
}

/// Huber's cost of a residual of length `e`.
fn huber(e: f64, delta: f64) -> f64 {
    if e <= delta {
        0.5 * e * e
    } else {
        delta * (e - 0.5 * delta)
    }
}

fn so3_exp(w: [f64; 3]) -> Matrix {
    let theta = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    let half = theta / 2.0;
    let s = if theta < 1e-12 { 0.5 } else { half.sin() / theta };
    rotation::matrix_from_quaternion([half.cos(), w[0] * s, w[1] * s, w[2] * s])
}

fn multiply(a: &Matrix, b: &Matrix) -> Matrix {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|m| a[i][m] * b[m][j]).sum()))
}

/// Solves the N x N system by Gaussian elimination with partial pivoting.
fn solve_linear<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-12 {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..N {
            let f = a[row][col] / a[col][col];
            let pivot_row = a[col];
            for (c, value) in a[row].iter_mut().enumerate().skip(col) {
                *value -= f * pivot_row[c];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; N];
    for row in (0..N).rev() {
        let s: f64 = (row + 1..N).map(|c| a[row][c] * x[c]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    Some(x)
}

/// The focal length the inliers ask for, as a ratio to the one given: the pose and a
/// common scale of fx and fy refined together (Gauss-Newton from the solved pose and
/// ratio 1). A camera whose focal length is off is otherwise refined to a pose moved
/// along its axis, with inliers that fit as well (models/RESULTS.md: 10 % off, ~0.36 m).
/// `None` when the inliers do not constrain it.
fn focal_ratio(
    points: &[[f32; 3]],
    pixels: &[[f32; 2]],
    inliers: &[usize],
    k: &Intrinsics,
    r: Matrix,
    t: [f64; 3],
) -> Option<f64> {
    if inliers.len() < 8 {
        return None;
    }
    let (mut r, mut t, mut scale) = (r, t, 1.0f64);
    for _ in 0..10 {
        let scaled = Intrinsics { fx: k.fx * scale, fy: k.fy * scale, ..*k };
        let mut h = [[0.0f64; 7]; 7];
        let mut g = [0.0f64; 7];
        for &i in inliers {
            let Some((e, c)) = residual(points[i], pixels[i], &scaled, &r, t) else { continue };
            let pose = jacobian(&scaled, c);
            // d(u, v) / d(ln scale) = (fx' x / z, fy' y / z).
            let focal = [scaled.fx * c[0] / c[2], scaled.fy * c[1] / c[2]];
            let mut j = [[0.0f64; 7]; 2];
            for row in 0..2 {
                j[row][..6].copy_from_slice(&pose[row]);
                j[row][6] = focal[row];
            }
            for a in 0..7 {
                g[a] += j[0][a] * e[0] + j[1][a] * e[1];
                for b in 0..7 {
                    h[a][b] += j[0][a] * j[0][b] + j[1][a] * j[1][b];
                }
            }
        }
        let step = solve_linear(h, g.map(|v| -v))?;
        let exp = so3_exp([step[0], step[1], step[2]]);
        r = multiply(&exp, &r);
        let t_rot = rotation::apply(&exp, t);
        t = [t_rot[0] + step[3], t_rot[1] + step[4], t_rot[2] + step[5]];
        scale *= step[6].exp();
        if step.iter().map(|v| v * v).sum::<f64>() < 1e-18 {
            break;
        }
    }
    scale.is_finite().then_some(scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    const K: Intrinsics = Intrinsics { width: 640, height: 480, fx: 525.0, fy: 525.0, cx: 319.5, cy: 239.5 };

    /// Points on a few planes in front of a camera at `centre` looking along `rotation`
    /// (camera-to-world), with their exact pixels.
    fn scene(rotation_c2w: [f64; 4], centre: [f64; 3], n: usize) -> (Vec<[f32; 3]>, Vec<[f32; 2]>) {
        let r = rotation::matrix_from_quaternion(rotation_c2w);
        let mut points = Vec::new();
        let mut pixels = Vec::new();
        for i in 0..n {
            let u = 20.0 + (i * 37 % 600) as f64;
            let v = 20.0 + (i * 53 % 440) as f64;
            let depth = 2.0 + (i % 5) as f64 * 0.7;
            let c = K.back_project(u, v, depth);
            let w = rotation::apply(&r, c);
            points.push([(w[0] + centre[0]) as f32, (w[1] + centre[1]) as f32, (w[2] + centre[2]) as f32]);
            pixels.push([u as f32, v as f32]);
        }
        (points, pixels)
    }

    #[test]
    fn recovers_the_pose_among_outliers_to_a_millimetre() {
        let q = {
            let q = [0.8_f64, 0.1, -0.5, 0.3];
            let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            q.map(|v| v / n)
        };
        let centre = [3.0, 2.0, 1.5];
        let (points, mut pixels) = scene(q, centre, 200);
        // A third of the pixels far off: wrong matches.
        for (i, p) in pixels.iter_mut().enumerate().filter(|(i, _)| i % 3 == 0) {
            p[0] = (p[0] + 150.0 + i as f32) % 640.0;
        }
        let solved = solve(&points, &pixels, &K, &PnpParams::default()).unwrap();
        let error = (0..3).map(|a| (solved.position[a] - centre[a]).powi(2)).sum::<f64>().sqrt();
        assert!(error < 1e-3, "{error} m");
        assert!(rotation::angle_deg(solved.orientation, q) < 0.05);
        assert!((130..=140).contains(&solved.inliers.len()), "{}", solved.inliers.len());
        assert!(solved.rmse_px < 0.1);
        // The same input, the same pose (seeded RANSAC).
        assert_eq!(solve(&points, &pixels, &K, &PnpParams::default()).unwrap(), solved);
    }

    /// The pose of `n` correspondences whose pixels carry a fixed pseudo-random noise of
    /// about `amplitude` pixels.
    fn noisy_solution(n: usize, amplitude: f32) -> (Solved, [f64; 3]) {
        let centre = [0.5, 0.2, -1.0];
        let (points, mut pixels) = scene([1.0, 0.0, 0.0, 0.0], centre, n);
        for (i, p) in pixels.iter_mut().enumerate() {
            let wave = |k: usize| ((i * k % 17) as f32 / 8.0 - 1.0) * amplitude;
            p[0] += wave(7);
            p[1] += wave(11);
        }
        (solve(&points, &pixels, &K, &PnpParams::default()).unwrap(), centre)
    }

    #[test]
    fn the_deviation_grows_with_pixel_noise_shrinks_with_more_points_and_bounds_the_error() {
        let (quiet, centre) = noisy_solution(200, 0.3);
        let (loud, _) = noisy_solution(200, 1.5);
        let (few, _) = noisy_solution(20, 1.5);
        let d = |s: &Solved| s.uncertainty.expect("a deviation").position_m;
        assert!(d(&loud) > 3.0 * d(&quiet), "{} vs {}", d(&loud), d(&quiet));
        assert!(d(&few) > 1.5 * d(&loud), "{} vs {}", d(&few), d(&loud));
        for s in [&quiet, &loud, &few] {
            let error = (0..3).map(|i| (s.position[i] - centre[i]).powi(2)).sum::<f64>().sqrt();
            assert!(error < 4.0 * d(s), "error {error} m against a deviation of {} m", d(s));
            assert!(s.uncertainty.unwrap().rotation_deg > 0.0);
        }
    }

    #[test]
    fn refuses_too_few_correspondences() {
        let (points, pixels) = scene([1.0, 0.0, 0.0, 0.0], [0.0; 3], 3);
        assert_eq!(solve(&points, &pixels, &K, &PnpParams::default()), Err(PnpError::TooFew(3)));
    }
}
