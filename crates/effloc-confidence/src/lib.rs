//! How far a pose can be trusted: the scene index an export carries (the network's
//! own descriptor of every training frame, with the frame's pose and name) and the
//! score computed from it. The same arithmetic as `models/effloc/confidence.py`,
//! which documents the score and fits its calibration; the served confidence equals
//! what evaluation computes (tested by the learning test).
//!
//! `index` parses the index and finds the nearest training frames (exact integer
//! cosines of int8 codes, so Rust and Python rank the same neighbours); `score` is a
//! pure function from that evidence and the calibration to the answer.

#![warn(missing_docs)]

pub mod geometric;
pub mod index;
pub mod score;

pub use geometric::GeometricCalibration;
pub use index::{IndexError, SceneIndex};
pub use score::{Basis, Confidence, ExpectedError, NearestFrame};
