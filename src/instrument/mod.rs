//! Instruments of the gonioreflectometer: the rotation stage carrying the light source
//! ([`motor`]) and the camera ([`camera`]). Each follows three layers: a pure codec, a
//! transport that owns the port, and a device actor reached through a cloneable handle.

pub mod camera;
pub mod motor;
