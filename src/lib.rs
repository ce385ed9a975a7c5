//! gonio: predicts the in-plane reflectance of rough metal surfaces from AFM profiles alone
//! (Kirchhoff approximation, MACF route of the thesis, ch. 8) and runs the gonioreflectometer
//! that measures it (TDC001 rotation stage, Nikon DSLR), behind a durable job queue and an
//! HTTP API.
//!
//! Layers, from the bottom; each uses only the ones before it: [`physics`] (pure numerics, no
//! I/O), [`afm`] (profile files), [`instrument`] (motor and camera: codec, transport, device
//! actor, emulators), [`store`] (SQLite: samples, AFM, sweeps and their state table,
//! predictions, calibrations), [`queue`] (the job table and its state table), [`sweep`] (plans
//! as data, the executor, the rig), [`config`] (the service configuration), [`service`] (every
//! workflow; the one place job, sweep and prediction states change), [`dashboard`] (the
//! browser page's embedded files), [`api`] (HTTP, serving the page at `/`).
//! [`cli`] holds the command-line front end used by `src/main.rs`. See ARCHITECTURE.md.

pub mod afm;
pub mod api;
pub mod cli;
pub mod config;
pub mod dashboard;
pub mod instrument;
pub mod physics;
pub mod queue;
pub mod service;
pub mod store;
pub mod sweep;
