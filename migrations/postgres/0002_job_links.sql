-- Jobs name the sweep or prediction they run in typed, indexed columns (as
-- migrations/sqlite/0002_job_links.sql). A database created here has no older rows to fill in.

ALTER TABLE jobs ADD COLUMN sweep_id BIGINT REFERENCES sweeps(id) ON DELETE SET NULL;
ALTER TABLE jobs ADD COLUMN prediction_id BIGINT REFERENCES predictions(id) ON DELETE SET NULL;

CREATE INDEX jobs_by_sweep ON jobs(sweep_id, id) WHERE sweep_id IS NOT NULL;
CREATE INDEX jobs_by_prediction ON jobs(prediction_id, id) WHERE prediction_id IS NOT NULL;
