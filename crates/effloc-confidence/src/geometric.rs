//! The confidence of a refined pose, from the geometry that found it. The network's
//! confidence says how far a regressed pose may be off from how much the frame looks
//! like its nearest training frames; a refined pose's error is set by its 2D-3D
//! evidence instead: how far its PnP inliers, with their residuals, let the pose move
//! (first-order covariance, [`Uncertainty`]). That deviation ranks refined poses by
//! error far better than the inlier count and reprojection error do (Spearman 0.52
//! against 0.36 on the shipped room's held-out frames, models/RESULTS.md), but it is
//! not itself the error (the map's 3D points carry errors of their own): the expected
//! error is a log-linear model of it, fitted on held-out frames with ground truth
//! (`effloc map calibrate`). The score uses the network's own formula and scale, so
//! refined and regressed scores rank on one axis.

use serde::{Deserialize, Serialize};

use super::score::{median, ExpectedError};
use effloc_geometry::Uncertainty;

/// The model-file metadata key of the calibration (JSON). It starts with the map's key,
/// so it travels, loads and is replaced with the map.
pub const METADATA_KEY: &str = "effloc.map.confidence";

/// Added to errors before their logarithm: a refined pose's error is millimetres and
/// degree hundredths, and a log of ~0 would let a handful of perfect frames decide the fit.
const ERROR_FLOOR_M: f64 = 1e-3;
const ERROR_FLOOR_DEG: f64 = 1e-2;
/// Smallest deviation taken at face value (a log of ~0 is as unhelpful).
const DEVIATION_FLOOR: f64 = 1e-6;
/// Fewest refined calibration frames to fit with some confidence.
pub const MIN_FRAMES: usize = 20;

/// ln(error + floor) = intercept + slope ln(deviation), for one axis (position or rotation).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisFit {
    /// ln of the error at a deviation of 1 (metres or degrees).
    pub intercept: f64,
    /// How the log error grows with the log deviation.
    pub slope: f64,
}

impl AxisFit {
    fn predict(&self, deviation: f64) -> f64 {
        (self.intercept + self.slope * deviation.max(DEVIATION_FLOOR).ln()).exp()
    }

    /// Least squares over (deviation, error) pairs; `None` when the deviations do not vary.
    fn fit(pairs: impl Iterator<Item = (f64, f64)>, floor: f64) -> Option<AxisFit> {
        let (x, y): (Vec<f64>, Vec<f64>) = pairs.map(|(d, e)| (d.max(DEVIATION_FLOOR).ln(), (e + floor).ln())).unzip();
        let n = x.len() as f64;
        let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
        let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
        let sxy: f64 = x.iter().zip(&y).map(|(a, b)| (a - mx) * (b - my)).sum();
        if sxx <= 1e-12 * n {
            return None;
        }
        let slope = sxy / sxx;
        Some(AxisFit { intercept: my - slope * mx, slope })
    }
}

/// The fitted model of one scene's refined poses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GeometricCalibration {
    /// Position error (m) against the position deviation.
    pub position: AxisFit,
    /// Rotation error (deg) against the rotation deviation.
    pub rotation: AxisFit,
    /// The errors that score 0.5 (the network's typical error when the model has a
    /// scene index): a refined and a regressed pose with the same expected error score
    /// the same.
    pub score_scale_m: f64,
    /// The same in degrees.
    pub score_scale_deg: f64,
    /// The refined calibration frames: their count, median error, and how many were
    /// more than 0.5 m off (a wrong place accepted).
    pub frames: usize,
    /// Their median position error, metres.
    pub typical_error_m: f64,
    /// Their median rotation error, degrees.
    pub typical_error_deg: f64,
    /// Of them, refined more than 0.5 m off.
    pub wrong_refined: usize,
    /// Where the calibration frames came from.
    pub source: String,
}

/// One refined calibration frame: its pose's deviation and its true errors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The deviation its inliers allow.
    pub deviation: Uncertainty,
    /// Its true position error, metres.
    pub error_m: f64,
    /// Its true rotation error, degrees.
    pub error_deg: f64,
}

/// Why a geometric calibration cannot be fitted or read.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CalibrationError {
    /// Fewer than [`MIN_FRAMES`] refined frames to fit on.
    #[error("{0} refined calibration frames; the geometric confidence needs at least {MIN_FRAMES} (use a larger held-out split)")]
    TooFewFrames(usize),
    /// Every frame's deviation is the same.
    #[error("the calibration frames' deviations do not vary: nothing to fit")]
    Degenerate,
    /// The model file's calibration is not one (a corrupt or foreign value).
    #[error("the geometric confidence's calibration (`{METADATA_KEY}`) is unreadable: {0}")]
    Unreadable(String),
}

impl GeometricCalibration {
    /// The calibration a model file carries, checked (finite fits, positive scales).
    pub fn from_json(text: &str) -> Result<GeometricCalibration, CalibrationError> {
        let c: GeometricCalibration =
            serde_json::from_str(text).map_err(|e| CalibrationError::Unreadable(e.to_string()))?;
        let (p, r) = (c.position, c.rotation);
        let finite = [p.intercept, p.slope, r.intercept, r.slope].iter().all(|v| v.is_finite());
        if !(finite && c.score_scale_m > 0.0 && c.score_scale_deg > 0.0) {
            return Err(CalibrationError::Unreadable(
                "coefficients must be finite and the score's scale positive".into(),
            ));
        }
        Ok(c)
    }

    /// What `effloc map calibrate` writes into the model file.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a calibration serializes")
    }

    /// The error a refined pose with this deviation typically had on the calibration frames.
    pub fn expected_error(&self, deviation: &Uncertainty) -> ExpectedError {
        ExpectedError {
            position_m: self.position.predict(deviation.position_m),
            rotation_deg: self.rotation.predict(deviation.rotation_deg).min(180.0),
        }
    }

    /// The score of a refined pose: the network's formula without its similarity gate
    /// (the geometry, not the look of the frame, vouches for it).
    pub fn score(&self, expected: &ExpectedError) -> f64 {
        let relative = (expected.position_m / self.score_scale_m * expected.rotation_deg / self.score_scale_deg).sqrt();
        1.0 / (1.0 + relative)
    }

    /// Fits the model to refined held-out frames. `score_scale`: the errors that score
    /// 0.5 (default: the refined frames' median).
    pub fn fit(
        samples: &[Sample],
        score_scale: Option<(f64, f64)>,
        source: String,
    ) -> Result<GeometricCalibration, CalibrationError> {
        if samples.len() < MIN_FRAMES {
            return Err(CalibrationError::TooFewFrames(samples.len()));
        }
        let position = AxisFit::fit(samples.iter().map(|s| (s.deviation.position_m, s.error_m)), ERROR_FLOOR_M)
            .ok_or(CalibrationError::Degenerate)?;
        let rotation = AxisFit::fit(samples.iter().map(|s| (s.deviation.rotation_deg, s.error_deg)), ERROR_FLOOR_DEG)
            .ok_or(CalibrationError::Degenerate)?;
        let typical_error_m = median(samples.iter().map(|s| s.error_m).collect());
        let typical_error_deg = median(samples.iter().map(|s| s.error_deg).collect());
        let (score_scale_m, score_scale_deg) = score_scale.unwrap_or((typical_error_m, typical_error_deg));
        Ok(GeometricCalibration {
            position,
            rotation,
            score_scale_m,
            score_scale_deg,
            frames: samples.len(),
            typical_error_m,
            typical_error_deg,
            wrong_refined: samples.iter().filter(|s| s.error_m > 0.5).count(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn deviation(position_m: f64, rotation_deg: f64) -> Uncertainty {
        Uncertainty { position_m, rotation_deg }
    }

    /// Frames whose error follows error + floor = 3 sqrt(deviation) (position) and
    /// 2 deviation (rotation).
    fn lawful_samples() -> Vec<Sample> {
        (1..=25)
            .map(|i| {
                let d = deviation(1e-4 * i as f64, 0.01 * i as f64);
                Sample {
                    deviation: d,
                    error_m: 3.0 * d.position_m.sqrt() - ERROR_FLOOR_M,
                    error_deg: 2.0 * d.rotation_deg - ERROR_FLOOR_DEG,
                }
            })
            .collect()
    }

    #[test]
    fn the_fit_recovers_a_power_law() {
        let c = GeometricCalibration::fit(&lawful_samples(), Some((0.5, 7.0)), "test".into()).unwrap();
        assert!((c.position.intercept - 3f64.ln()).abs() < 1e-9 && (c.position.slope - 0.5).abs() < 1e-9, "{c:?}");
        assert!((c.rotation.intercept - 2f64.ln()).abs() < 1e-9 && (c.rotation.slope - 1.0).abs() < 1e-9);
        let e = c.expected_error(&deviation(4e-4, 0.3));
        assert!((e.position_m - 0.06).abs() < 1e-9 && (e.rotation_deg - 0.6).abs() < 1e-9, "{e:?}");
        assert_eq!((c.frames, c.wrong_refined), (25, 0));
    }

    #[test]
    fn a_steadier_pose_scores_higher_and_the_network_s_typical_error_scores_a_half() {
        let c = GeometricCalibration::fit(&lawful_samples(), Some((0.5, 7.0)), "test".into()).unwrap();
        let shaky = c.score(&c.expected_error(&deviation(2e-3, 0.2)));
        let steady = c.score(&c.expected_error(&deviation(1e-4, 0.01)));
        assert!(steady > shaky && shaky > 0.8, "{shaky} {steady}");
        let typical = c.score(&ExpectedError { position_m: 0.5, rotation_deg: 7.0 });
        assert!((typical - 0.5).abs() < 1e-12);
        assert!(c.expected_error(&deviation(0.0, 0.0)).position_m.is_finite(), "a zero deviation is floored");
    }

    #[test]
    fn too_few_or_identical_frames_are_refused_with_a_reason() {
        let samples = lawful_samples();
        assert_eq!(GeometricCalibration::fit(&samples[..5], None, "x".into()), Err(CalibrationError::TooFewFrames(5)));
        let same = vec![samples[0]; 25];
        assert_eq!(GeometricCalibration::fit(&same, None, "x".into()), Err(CalibrationError::Degenerate));
    }

    #[test]
    fn the_calibration_round_trips_and_a_broken_one_is_refused() {
        let c = GeometricCalibration::fit(&lawful_samples(), None, "val split".into()).unwrap();
        assert_eq!(GeometricCalibration::from_json(&c.to_json()).unwrap(), c);
        assert!(GeometricCalibration::from_json("{\"position\": {\"intercept\": 1}}").is_err());
        let mut zero = c.clone();
        zero.score_scale_m = 0.0;
        let err = GeometricCalibration::from_json(&zero.to_json()).unwrap_err();
        assert!(err.to_string().contains("effloc.map.confidence"), "{err}");
    }
}
