//! Geometric refinement: from a regressed pose (metre-level) to a pose computed from
//! the scene's own geometry (centimetre-level), and the evidence that says whether to
//! trust it.
//!
//! The path, one module per step: the query's grey pixels become ORB [`features`]; the
//! scene [`map`] (the training frames' features with their 3D points, built from
//! colour, depth and poses by [`build`]) gives the frames near the regressed pose;
//! [`matching`] pairs the query's descriptors with theirs; [`pnp`] solves the pose
//! from those 2D-3D pairs in RANSAC and refines it; [`refine`] runs the whole path for
//! one frame and decides, by a pure policy, whether the refined pose is accepted; a
//! pose on one flat picture is checked against the mapped frames' coarse [`view`]s.
//! [`camera`] holds the pinhole intrinsics and [`rotation`] the few rotation
//! conversions the poses need. The layouts a map is built from have a reader each
//! ([`sevenscenes`], [`cambridge`] with its VisualSFM model [`nvm`], [`colmap`]); the
//! points of a reconstruction, where a layout has one, check its poses and camera
//! ([`reconstruction`]) before [`triangulate`] builds the map's own points.
//!
//! The same feature extraction serves the map's frames and the queries, so they match
//! exactly (one implementation, in Rust).

#![warn(missing_docs)]

pub mod build;
pub mod cambridge;
pub mod camera;
pub mod colmap;
pub mod features;
pub mod map;
pub mod matching;
pub mod nvm;
pub mod pnp;
pub mod reconstruction;
pub mod refine;
pub mod rotation;
pub mod sevenscenes;
pub mod support;
pub mod triangulate;
pub mod view;

pub use camera::{Intrinsics, IntrinsicsError};
pub use features::{Features, GreyImage};
pub use map::{MapError, MapFrame, SceneMap};
pub use pnp::Uncertainty;
pub use refine::{InSceneGate, Outcome, RefineParams, Refinement, Rejection};
