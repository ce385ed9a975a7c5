-- The renderer table of a BRDF prediction (a `brdf` request on POST /api/v1/predictions): the
-- NumPy .npy bytes `gonio brdf --npy` writes (little-endian float64, layout in the prediction's
-- parameters), one row per BRDF prediction. The CSV renderings live in predictions.csv and
-- predictions.csv_components as for a curve. The compute job writes the row just before the
-- transaction that ends the job (a rerun overwrites it); it is served only once the prediction
-- is done.

CREATE TABLE prediction_tables (
    prediction_id  INTEGER PRIMARY KEY REFERENCES predictions(id) ON DELETE CASCADE,
    npy            BLOB NOT NULL,
    created_at     INTEGER NOT NULL
);
