//! HTTP API (axum): the only module that knows HTTP and JSON request shapes.
