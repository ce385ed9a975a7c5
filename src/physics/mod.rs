//! Physics: pure, synchronous numerics of the forward model (PHYSICS.md, thesis ch. 3, 4, 8).
//! Knows nothing of tokio, sqlx or HTTP. Lengths in um, angles in radians.

pub mod profile;

pub use profile::{ProfileError, ProfileSet};
