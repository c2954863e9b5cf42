//! Rotations as the poses need them: 3x3 row-major matrices and w-first unit
//! quaternions (the service's convention, w >= 0).

/// A 3 x 3 matrix, row after row.
pub type Matrix = [[f64; 3]; 3];

/// Rotation matrix of a unit quaternion (w, x, y, z).
pub fn matrix_from_quaternion(q: [f64; 4]) -> Matrix {
    let n = (q.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ]
}

/// Unit quaternion (w >= 0) of a rotation matrix (Shepperd's method: the largest
/// diagonal term first, so no branch divides by a small number).
pub fn quaternion_from_matrix(m: &Matrix) -> [f64; 4] {
    let trace = m[0][0] + m[1][1] + m[2][2];
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    } else if m[0][0] > m[1][1] && m[0][0] > m[2][2] {
        let s = (1.0 + m[0][0] - m[1][1] - m[2][2]).sqrt() * 2.0;
        [(m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s]
    } else if m[1][1] > m[2][2] {
        let s = (1.0 + m[1][1] - m[0][0] - m[2][2]).sqrt() * 2.0;
        [(m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s]
    } else {
        let s = (1.0 + m[2][2] - m[0][0] - m[1][1]).sqrt() * 2.0;
        [(m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s]
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    q.map(|v| sign * v / n)
}

/// `m` transposed (a rotation's inverse).
pub fn transpose(m: &Matrix) -> Matrix {
    std::array::from_fn(|i| std::array::from_fn(|j| m[j][i]))
}

/// `m` times `v`.
pub fn apply(m: &Matrix, v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2])
}

/// Angle in degrees between two rotations given as unit quaternions (sign-free).
pub fn angle_deg(p: [f64; 4], q: [f64; 4]) -> f64 {
    let dot = p.iter().zip(q).map(|(a, b)| a * b).sum::<f64>().abs().min(1.0);
    2.0 * dot.acos().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_and_matrix_round_trip_in_every_branch() {
        for q in [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.5, 0.5, -0.5, 0.5],
            [0.9, 0.1, -0.3, 0.2],
        ] {
            let n = q.iter().map(|v: &f64| v * v).sum::<f64>().sqrt();
            let q = q.map(|v| v / n);
            let back = quaternion_from_matrix(&matrix_from_quaternion(q));
            assert!(angle_deg(q, back) < 1e-6, "{q:?} -> {back:?}");
            assert!(back[0] >= 0.0);
        }
    }

    #[test]
    fn the_transpose_undoes_the_rotation() {
        let m = matrix_from_quaternion([0.9, 0.1, -0.3, 0.2]);
        let v = apply(&transpose(&m), apply(&m, [1.0, 2.0, 3.0]));
        assert!(v.iter().zip([1.0, 2.0, 3.0]).all(|(a, b)| (a - b).abs() < 1e-12));
        assert!((angle_deg([1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]) - 180.0).abs() < 1e-9);
    }
}
