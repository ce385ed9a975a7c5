-- Leases for jobs claimed by a worker process, and the worker processes themselves, so that a
-- shared database can have compute workers on several hosts (see the PostgreSQL twin of this
-- file). A claimed job names its worker and how long that worker holds it; the worker renews
-- the lease with a heartbeat, and a job whose lease ran out is queued again by a reaper.

ALTER TABLE jobs ADD COLUMN worker_id TEXT;
ALTER TABLE jobs ADD COLUMN leased_until INTEGER;
CREATE INDEX jobs_by_lease ON jobs(leased_until) WHERE state = 'running';
CREATE INDEX jobs_by_worker ON jobs(worker_id) WHERE state = 'running';

-- One row per process that runs jobs (`gonio serve` and every `gonio worker`).
CREATE TABLE workers (
    id            TEXT PRIMARY KEY,              -- host:pid:start ms, unique per process
    role          TEXT NOT NULL CHECK (role IN ('serve','worker')),
    host          TEXT NOT NULL,
    pid           INTEGER NOT NULL,
    version       TEXT NOT NULL,
    slots         INTEGER NOT NULL,              -- compute jobs it runs at once
    load1         REAL,                          -- the host's 1-minute load average
    started_at    INTEGER NOT NULL,
    heartbeat_at  INTEGER NOT NULL,
    stopped_at    INTEGER
);
