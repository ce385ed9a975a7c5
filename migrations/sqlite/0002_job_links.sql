-- Jobs name the sweep or prediction they run in typed, indexed columns, so that finding a
-- sweep's job is an index lookup instead of a scan of every job's payload JSON. Existing rows
-- are filled in from their payload; the payload stays the job's full description. Deleting the
-- prediction (with its sample) keeps the job and its history, with the link cleared.

ALTER TABLE jobs ADD COLUMN sweep_id INTEGER REFERENCES sweeps(id) ON DELETE SET NULL;
ALTER TABLE jobs ADD COLUMN prediction_id INTEGER REFERENCES predictions(id) ON DELETE SET NULL;

UPDATE jobs SET sweep_id = json_extract(payload, '$.sweep_id')
    WHERE kind = 'sweep' AND json_extract(payload, '$.sweep_id') IN (SELECT id FROM sweeps);
UPDATE jobs SET prediction_id = json_extract(payload, '$.prediction_id')
    WHERE kind = 'predict' AND json_extract(payload, '$.prediction_id') IN (SELECT id FROM predictions);

CREATE INDEX jobs_by_sweep ON jobs(sweep_id, id) WHERE sweep_id IS NOT NULL;
CREATE INDEX jobs_by_prediction ON jobs(prediction_id, id) WHERE prediction_id IS NOT NULL;
