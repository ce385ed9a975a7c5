//! Camera capture (libgphoto2 or simulated) and HDR radiometry (raw frames to flux).
