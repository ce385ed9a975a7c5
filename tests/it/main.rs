//! Integration tests, one binary with a module per area (ripgrep's layout). Shared AFM sample
//! files live in `tests/data/afm` (see its README for their origin and licence).

mod afm;
mod aniso;
mod brdf_api;
mod camera;
mod contract;
mod dashboard;
mod faults;
mod microfacet;
mod motor;
mod peer;
mod physics;
mod server;
mod workers;
