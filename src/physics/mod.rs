//! Physics: pure, synchronous numerics of the forward model (PHYSICS.md, thesis ch. 3, 4, 8).
//! Knows nothing of tokio, sqlx or HTTP. Lengths in um, angles in radians.

pub mod fresnel;
pub mod geometry;
pub mod macf;
pub mod material;
pub mod mpsd;
pub mod predict;
pub mod profile;
pub mod synth;
pub mod truth;

pub use predict::{
    AzimuthCurve, Method, PhysicsError, PredictRequest, Prediction, PredictionReport, predict,
};
pub use profile::{ProfileError, ProfileSet};
