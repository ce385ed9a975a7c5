-- The renderer table of a BRDF prediction: the .npy bytes `gonio brdf --npy` writes (see the
-- SQLite twin of this file).

CREATE TABLE prediction_tables (
    prediction_id  BIGINT PRIMARY KEY REFERENCES predictions(id) ON DELETE CASCADE,
    npy            BYTEA NOT NULL,
    created_at     BIGINT NOT NULL
);
