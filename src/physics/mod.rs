//! Physics: pure, synchronous numerics of the forward model (PHYSICS.md, thesis ch. 3, 4, 8).
//! Knows nothing of tokio, sqlx or HTTP. Lengths in um, angles in radians.
//!
//! Flow of a prediction ([`predict()`]): [`ProfileSet`]s (scan lines, tilt already removed by
//! `afm::batch`) → [`mpsd`] (1D modulated PSDs per set and half-vector height hz, Eq. 4.4) →
//! [`macf`] (unbiased 1D MACF slices, coherent plateau, default bandlimit, circumferential
//! interpolation, Eq. 8.18–8.19) → [`predict`] (projection and 1D transform, Eq. 8.21; Fresnel
//! from [`fresnel`], geometry from [`geometry`]; Eq. 4.6) → [`Prediction`] with its
//! [`PredictionReport`]. [`material`] holds optical constants; [`truth`] and [`synth`] are the
//! independent references and synthetic surfaces the tests and simulators use.

pub mod brdf;
pub mod fresnel;
pub mod geometry;
pub mod heightfield;
pub mod kirchhoff2d;
pub mod macf;
pub mod material;
pub mod microfacet;
pub mod mpsd;
pub mod predict;
pub mod profile;
pub mod synth;
pub mod truth;

pub use heightfield::{Heightfield, HeightfieldError};
pub use macf::Interpolation;
pub use predict::{
    Accuracy, AzimuthCurve, Bandlimit, HZ_MIN, HzSampling, Method, PhysicsError, Precision,
    PredictRequest, Prediction, PredictionReport, Progress, Resample, predict, predict_observed,
};
pub use profile::{ProfileError, ProfileSet};
