-- gonio store, first schema. Angles in degrees (as at every interface), lengths in um, times
-- as Unix milliseconds (UTC), JSON in TEXT columns checked with json_valid. Files (raw uploads, raw
-- frames, intensity maps) live in the data directory; rows hold paths relative to it.

CREATE TABLE samples (
    id          INTEGER PRIMARY KEY,
    name        TEXT NOT NULL UNIQUE CHECK (length(name) > 0),
    material    TEXT NOT NULL,
    notes       TEXT NOT NULL DEFAULT '',
    created_at  INTEGER NOT NULL,
    updated_at  INTEGER NOT NULL
);

-- One upload of AFM files taken without remounting the head (a tilt batch, thesis §5.3.3).
CREATE TABLE afm_batches (
    id           INTEGER PRIMARY KEY,
    sample_id    INTEGER NOT NULL REFERENCES samples(id) ON DELETE CASCADE,
    name         TEXT NOT NULL,
    azimuth_deg  REAL NOT NULL,
    channel      TEXT,                          -- selector as given, NULL = topography default
    stats        TEXT NOT NULL CHECK (json_valid(stats)),  -- afm::batch::BatchStats and tilt
    created_at   INTEGER NOT NULL
);

-- One file of a batch: the raw upload kept byte for byte, and the profile set parsed from it.
CREATE TABLE afm_profiles (
    id           INTEGER PRIMARY KEY,
    batch_id     INTEGER NOT NULL REFERENCES afm_batches(id) ON DELETE CASCADE,
    file_name    TEXT NOT NULL,
    raw_path     TEXT NOT NULL,                 -- relative to the data dir
    format       TEXT NOT NULL,
    channel      TEXT NOT NULL,                 -- name of the channel actually used
    azimuth_deg  REAL NOT NULL,
    dx_um        REAL NOT NULL CHECK (dx_um > 0),
    lines        INTEGER NOT NULL CHECK (lines > 0),
    points       INTEGER NOT NULL CHECK (points >= 4),
    heights      BLOB NOT NULL,                 -- lines*points little-endian f64, um, tilt removed
    UNIQUE (batch_id, file_name)
);

CREATE TABLE sweeps (
    id             INTEGER PRIMARY KEY,
    sample_id      INTEGER NOT NULL REFERENCES samples(id) ON DELETE RESTRICT,
    plan           TEXT NOT NULL CHECK (json_valid(plan)),   -- sweep::SweepPlan as submitted
    theta_v_deg    REAL NOT NULL,
    azimuths_deg   TEXT NOT NULL CHECK (json_valid(azimuths_deg)),
    total_steps    INTEGER NOT NULL,
    state          TEXT NOT NULL CHECK (state IN
                     ('queued','running','paused','completed','aborted','failed','interrupted')),
    last_error     TEXT,
    created_at     INTEGER NOT NULL,
    started_at     INTEGER,
    finished_at    INTEGER
);

-- One measured angle. UNIQUE(sweep_id, step_index): a resumed sweep can never store a point twice.
CREATE TABLE sweep_points (
    id             INTEGER PRIMARY KEY,
    sweep_id       INTEGER NOT NULL REFERENCES sweeps(id) ON DELETE CASCADE,
    step_index     INTEGER NOT NULL,
    azimuth_deg    REAL NOT NULL,
    repeat_index   INTEGER NOT NULL,
    theta_l_deg    REAL NOT NULL,               -- commanded
    position_deg   REAL NOT NULL,               -- reported by the stage after the move
    exposures_s    TEXT NOT NULL CHECK (json_valid(exposures_s)),
    flux           REAL NOT NULL,               -- counts per second summed over the ROI
    sigma          REAL NOT NULL,
    valid_pixels   INTEGER NOT NULL,
    roi            TEXT NOT NULL CHECK (json_valid(roi)),
    frame_paths    TEXT NOT NULL CHECK (json_valid(frame_paths)),
    map_path       TEXT,
    moved_at       INTEGER NOT NULL,
    captured_at    INTEGER NOT NULL,
    stored_at      INTEGER NOT NULL,
    UNIQUE (sweep_id, step_index)
);

CREATE TABLE predictions (
    id           INTEGER PRIMARY KEY,
    sample_id    INTEGER NOT NULL REFERENCES samples(id) ON DELETE CASCADE,
    method       TEXT NOT NULL,
    params       TEXT NOT NULL CHECK (json_valid(params)),    -- the request as submitted
    batch_ids    TEXT NOT NULL CHECK (json_valid(batch_ids)),
    state        TEXT NOT NULL CHECK (state IN ('pending','done','failed')),
    result       TEXT CHECK (result IS NULL OR json_valid(result)),  -- angles and curves
    report       TEXT CHECK (report IS NULL OR json_valid(report)),
    csv          TEXT,                          -- Prediction::write_csv, intensity only
    csv_components TEXT,                        -- the same with diffuse and coherent columns
    error        TEXT,
    created_at   INTEGER NOT NULL,
    finished_at  INTEGER
);

-- G relates predicted flux (um², G = 1) to measured counts/s for one material and setup.
CREATE TABLE calibrations (
    id                INTEGER PRIMARY KEY,
    material          TEXT NOT NULL,
    setup             TEXT NOT NULL,
    g                 REAL NOT NULL,
    reference_sweep   INTEGER NOT NULL REFERENCES sweeps(id) ON DELETE RESTRICT,
    reference_pred    INTEGER NOT NULL REFERENCES predictions(id) ON DELETE RESTRICT,
    nrmse             REAL NOT NULL,
    peak_ratio_error  REAL NOT NULL,
    points            INTEGER NOT NULL,
    created_at        INTEGER NOT NULL
);
CREATE INDEX calibrations_by_material ON calibrations(material, setup, id);

CREATE TABLE jobs (
    id            INTEGER PRIMARY KEY,
    kind          TEXT NOT NULL,                -- sweep | home | move | predict
    lane          TEXT NOT NULL CHECK (lane IN ('instrument','compute')),
    state         TEXT NOT NULL CHECK (state IN
                    ('queued','running','succeeded','failed','cancelled','interrupted')),
    priority      INTEGER NOT NULL DEFAULT 0,   -- higher runs first
    position      INTEGER NOT NULL,             -- FIFO order within a priority; reorder rewrites it
    payload       TEXT NOT NULL CHECK (json_valid(payload)),
    attempts      INTEGER NOT NULL DEFAULT 0,
    max_attempts  INTEGER NOT NULL DEFAULT 3,
    not_before    INTEGER,                         -- retry backoff
    cancel_requested INTEGER NOT NULL DEFAULT 0,
    progress      TEXT CHECK (progress IS NULL OR json_valid(progress)),
    exit_status   TEXT CHECK (exit_status IS NULL OR exit_status IN ('success','aborted','failed')),
    error         TEXT,
    created_at    INTEGER NOT NULL,
    started_at    INTEGER,
    finished_at   INTEGER
);
CREATE INDEX jobs_ready ON jobs(lane, state, priority DESC, position);

CREATE TABLE job_history (
    id          INTEGER PRIMARY KEY,
    job_id      INTEGER NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    from_state  TEXT,
    to_state    TEXT NOT NULL,
    at          INTEGER NOT NULL,
    message     TEXT
);
CREATE INDEX job_history_by_job ON job_history(job_id, id);
