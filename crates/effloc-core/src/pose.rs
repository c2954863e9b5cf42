//! The network's raw output -> a camera pose, following AtLoc / MapNet:
//! `[t_norm (3), log q (3)]`, position = t_norm * std + mean (metres),
//! orientation = qexp(log q) = [cos|l|, sinc(|l|/pi) l], w-first, on w >= 0.

use serde::Serialize;

/// A unit quaternion, w first.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Quaternion {
    /// The scalar part: cos(angle / 2).
    pub w: f64,
    /// The vector part along x: sin(angle / 2) times the axis's x.
    pub x: f64,
    /// The vector part along y.
    pub y: f64,
    /// The vector part along z.
    pub z: f64,
}

/// A camera's pose in the scene's frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Pose {
    /// Camera position in metres, in the scene's frame.
    pub position: [f64; 3],
    /// The camera's orientation (camera to scene), w >= 0.
    pub orientation: Quaternion,
    /// The network's log-quaternion, as regressed.
    pub log_quaternion: [f64; 3],
}

/// Per-axis translation statistics of the training set (the model file's metadata).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TranslationStats {
    /// Mean position of the training frames, metres.
    pub mean: [f64; 3],
    /// Standard deviation of their positions, metres, per axis.
    pub std: [f64; 3],
}

impl Pose {
    /// The pose a network output `[t_norm, log q]` stands for.
    pub fn from_output(raw: &[f32; 6], stats: &TranslationStats) -> Pose {
        let position = std::array::from_fn(|i| f64::from(raw[i]) * stats.std[i] + stats.mean[i]);
        let log_quaternion = [f64::from(raw[3]), f64::from(raw[4]), f64::from(raw[5])];
        Pose { position, orientation: qexp(log_quaternion), log_quaternion }
    }
}

impl Pose {
    /// The same position with another orientation (its log-quaternion to match).
    pub fn with_orientation(self, orientation: Quaternion) -> Pose {
        let orientation = hemisphere(orientation);
        Pose { orientation, log_quaternion: qlog(orientation), ..self }
    }
}

/// numpy's normalised sinc: sin(pi x) / (pi x), 1 at 0.
fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let px = std::f64::consts::PI * x;
        px.sin() / px
    }
}

/// The unit quaternion of a log-quaternion `l` (MapNet's qexp), on w >= 0.
pub fn qexp(l: [f64; 3]) -> Quaternion {
    let n = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
    let s = sinc(n / std::f64::consts::PI);
    hemisphere(Quaternion { w: n.cos(), x: s * l[0], y: s * l[1], z: s * l[2] })
}

/// q and -q are the same rotation; keep the one with w >= 0.
pub(crate) fn hemisphere(q: Quaternion) -> Quaternion {
    if q.w < 0.0 {
        Quaternion { w: -q.w, x: -q.x, y: -q.y, z: -q.z }
    } else {
        q
    }
}

/// The log-quaternion of `q` (MapNet's qlog): the inverse of [`qexp`].
pub fn qlog(q: Quaternion) -> [f64; 3] {
    let q = hemisphere(q);
    let v = (q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
    if v == 0.0 {
        return [0.0; 3];
    }
    let a = q.w.clamp(-1.0, 1.0).acos() / v;
    [a * q.x, a * q.y, a * q.z]
}

/// Angle between two orientations in degrees: 2 acos(|<p, q>|).
pub fn angle_between_deg(p: Quaternion, q: Quaternion) -> f64 {
    let np = (p.w * p.w + p.x * p.x + p.y * p.y + p.z * p.z).sqrt();
    let nq = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
    let d = ((p.w * q.w + p.x * q.x + p.y * q.y + p.z * q.z) / (np * nq)).abs().clamp(0.0, 1.0);
    (2.0 * d.acos()).to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn qexp_known_value_and_unit_length() {
        let q = qexp([0.0, 0.0, std::f64::consts::FRAC_PI_4]);
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!((q.w - h).abs() < 1e-12 && (q.z - h).abs() < 1e-12 && q.x == 0.0);
        let q = qexp([3.0, -2.0, 1.5]);
        let n = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
        assert!((n - 1.0).abs() < 1e-12);
        assert!(q.w >= 0.0);
    }

    #[test]
    fn qlog_inverts_qexp() {
        for l in [[0.1, -0.2, 0.3], [1.0, 0.2, -0.4], [0.0, 0.0, 0.0]] {
            let back = qlog(qexp(l));
            for i in 0..3 {
                assert!((back[i] - l[i]).abs() < 1e-12, "{l:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn denormalises_translation_per_axis() {
        let stats = TranslationStats { mean: [10.0, -2.0, 0.5], std: [2.0, 4.0, 0.25] };
        let pose = Pose::from_output(&[1.0, 0.5, -2.0, 0.0, 0.0, 0.0], &stats);
        assert_eq!(pose.position, [12.0, 0.0, 0.0]);
        assert_eq!(pose.orientation, Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 });
    }

    #[test]
    fn angle_between_ignores_sign() {
        let q = qexp([0.0, 0.2, 0.0]);
        let neg = Quaternion { w: -q.w, x: -q.x, y: -q.y, z: -q.z };
        assert!(angle_between_deg(q, neg) < 1e-6);
        let ident = Quaternion { w: 1.0, x: 0.0, y: 0.0, z: 0.0 };
        assert!((angle_between_deg(q, ident) - 0.4f64.to_degrees()).abs() < 1e-9);
    }
}
