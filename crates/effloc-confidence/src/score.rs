//! The confidence of one pose: a pure function of the pose, its nearest training
//! frames and the calibration (`models/effloc/confidence.py` documents the formula).

use serde::Serialize;

use super::geometric::GeometricCalibration;
use super::index::{Neighbour, SceneIndex};
use effloc_core::pose::{angle_between_deg, Pose, Quaternion};
use effloc_geometry::Uncertainty;

/// What a fleet reads beside the pose.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Confidence {
    /// In [0, 1], higher = more trustworthy.
    pub score: f64,
    /// The frame looks like the scene: similarity >= the model's threshold, which
    /// keeps 95 % of the calibration frames (or the scene's geometry confirmed the pose).
    pub in_scene: bool,
    /// Absent for a frame out of the scene: no calibration frame says what the error
    /// of a pose of elsewhere is (it has none that means anything).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expected_error: Option<ExpectedError>,
    /// What the confidence was built on.
    pub basis: Basis,
    /// The training frame most like this one (by the network's descriptor).
    pub nearest: NearestFrame,
}

/// What a confidence was built on.
#[derive(Debug, Clone, Copy, Serialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Basis {
    /// The network's descriptor: similarity to the nearest training frames and the
    /// pose's agreement with theirs.
    Descriptor,
    /// The refined pose's geometry: the deviation its PnP inliers allow.
    Geometry,
}

impl Basis {
    /// The word both protocols answer (`basis`).
    pub fn label(self) -> &'static str {
        match self {
            Basis::Descriptor => "descriptor",
            Basis::Geometry => "geometry",
        }
    }
}

impl Confidence {
    /// The confidence of a refined pose: the geometry's score and expected error; the
    /// nearest frame stays the network's (it is what the descriptor saw).
    pub fn refined(self, calibration: &GeometricCalibration, deviation: &Uncertainty) -> Confidence {
        let expected = calibration.expected_error(deviation);
        Confidence {
            score: calibration.score(&expected),
            in_scene: true,
            expected_error: Some(expected),
            basis: Basis::Geometry,
            nearest: self.nearest,
        }
    }
}

/// The error a frame with this evidence typically had on the calibration frames.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct ExpectedError {
    /// Metres.
    pub position_m: f64,
    /// Degrees.
    pub rotation_deg: f64,
}

/// The most similar training frame.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct NearestFrame {
    /// Its image, as the dataset names it.
    pub name: String,
    /// Cosine of its descriptor with the query's.
    pub similarity: f64,
    /// Its recorded position, metres.
    pub position: [f64; 3],
    /// Its recorded orientation.
    pub orientation: Quaternion,
}

/// The confidence of `pose`, whose image had `descriptor`.
pub fn assess(index: &SceneIndex, descriptor: &[f32], pose: &Pose) -> Option<Confidence> {
    let near = index.nearest(descriptor, index.k);
    let first = *near.first()?;
    let (distances, angles): (Vec<f64>, Vec<f64>) = near
        .iter()
        .map(|n: &Neighbour| {
            let (p, q) = index.pose(n.frame);
            let d = (0..3).map(|i| (pose.position[i] - p[i]).powi(2)).sum::<f64>().sqrt();
            (d, angle_between_deg(pose.orientation, Quaternion { w: q[0], x: q[1], y: q[2], z: q[3] }))
        })
        .unzip();
    let evidence =
        Evidence { similarity: first.similarity, agreement_m: median(distances), agreement_deg: median(angles) };
    let (position, orientation) = index.pose(first.frame);
    let (score, in_scene, expected_error) = score(index, &evidence);
    Some(Confidence {
        score,
        in_scene,
        expected_error: in_scene.then_some(expected_error),
        basis: Basis::Descriptor,
        nearest: NearestFrame {
            name: index.name(first.frame).to_string(),
            similarity: first.similarity,
            position,
            orientation: Quaternion { w: orientation[0], x: orientation[1], y: orientation[2], z: orientation[3] },
        },
    })
}

/// What the index says about one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evidence {
    /// Cosine with the nearest training frame.
    pub similarity: f64,
    /// Median distance / angle from the pose to the K nearest frames' poses.
    pub agreement_m: f64,
    /// The same in degrees.
    pub agreement_deg: f64,
}

/// (score, in_scene, expected error) from the evidence, in the order of operations
/// of `confidence.assess` so both give the same floats.
pub fn score(index: &SceneIndex, e: &Evidence) -> (f64, bool, ExpectedError) {
    let c = &index.calibration;
    let linear = |coef: &[f64; 3], agreement: f64, floor: f64| {
        (coef[0] + coef[1] * (agreement + floor).ln() + coef[2] * e.similarity).exp()
    };
    let position_m = linear(&c.position_coef, e.agreement_m, index.agreement_floor_m);
    // No rotation is more than 180 degrees off.
    let rotation_deg = linear(&c.rotation_coef, e.agreement_deg, index.agreement_floor_deg).min(180.0);
    let width = ((c.median_similarity - c.threshold) / index.gate_steps).max(1e-3);
    let gate = 1.0 / (1.0 + (-(e.similarity - c.threshold) / width).exp());
    let relative = (position_m / c.typical_error_m * rotation_deg / c.typical_error_deg).sqrt();
    (gate / (1.0 + relative), e.similarity >= c.threshold, ExpectedError { position_m, rotation_deg })
}

/// numpy's median: the middle value, or the mean of the two middle ones.
pub fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    match n {
        0 => f64::NAN,
        _ if n % 2 == 1 => values[n / 2],
        _ => (values[n / 2 - 1] + values[n / 2]) / 2.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::tests::{metadata, parse};
    use effloc_core::pose::qexp;

    fn index() -> SceneIndex {
        let codes = vec![vec![127, 0, 0], vec![0, 127, 0], vec![90, 90, 0]];
        let poses = [
            [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            [4.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        ];
        parse(&metadata(&codes, &poses, 0.5)).unwrap().unwrap()
    }

    fn pose_at(x: f64) -> Pose {
        Pose { position: [x, 0.0, 0.0], orientation: qexp([0.0; 3]), log_quaternion: [0.0; 3] }
    }

    #[test]
    fn a_pose_that_agrees_with_its_neighbours_scores_higher_than_one_that_does_not() {
        let index = index();
        // K = 2: the nearest frames of [1, 0.1, 0] are 0 (at x 0) and 2 (at x 1).
        let agrees = assess(&index, &[1.0, 0.1, 0.0], &pose_at(0.5)).unwrap();
        let disagrees = assess(&index, &[1.0, 0.1, 0.0], &pose_at(3.5)).unwrap();
        assert_eq!(agrees.nearest.name, "frame-0");
        assert_eq!(agrees.nearest.position, [0.0, 0.0, 0.0]);
        assert!(agrees.in_scene && disagrees.in_scene);
        assert!(agrees.score > disagrees.score, "{agrees:?} vs {disagrees:?}");
        let (agrees_m, disagrees_m) =
            (agrees.expected_error.unwrap().position_m, disagrees.expected_error.unwrap().position_m);
        assert!(agrees_m < disagrees_m);
        // Calibration of the fixture: ln err = ln(agreement + floor), i.e. err = agreement + floor.
        assert!((agrees_m - (0.5 + 0.05)).abs() < 1e-9);
        assert_eq!(agrees.basis, Basis::Descriptor);
        assert!(agrees.score > 0.0 && agrees.score < 1.0);
    }

    #[test]
    fn a_frame_unlike_the_scene_is_out_of_scene_with_a_low_score() {
        let index = index();
        let outside = assess(&index, &[0.0, 0.0, 1.0], &pose_at(0.5)).unwrap();
        assert!(!outside.in_scene);
        assert_eq!(outside.expected_error, None, "no error is expected of a frame of elsewhere");
        assert!(outside.nearest.similarity < 0.5);
        let inside = assess(&index, &[1.0, 0.0, 0.0], &pose_at(0.5)).unwrap();
        assert!(outside.score < 0.5 * inside.score, "{} vs {}", outside.score, inside.score);
    }

    #[test]
    fn median_is_numpys() {
        assert_eq!(median(vec![3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(vec![4.0, 1.0, 2.0, 3.0]), 2.5);
    }
}
