//! SQLite store (sqlx): samples, AFM batches, sweeps and points, predictions, calibrations, jobs.
