-- The gallery in PostgreSQL + pgvector: the same catalog as migrations/sqlite, with the window
-- descriptors in a `vector` column instead of segment files, and the images in a table that every
-- node reads. The database is the single source of truth.
CREATE EXTENSION IF NOT EXISTS vector;

-- Build settings (`config`: the GalleryConfig as JSON), the calibration, the window encoding, and
-- `generation`, bumped by every write so other nodes know to reload their view.
CREATE TABLE gallery_meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
INSERT INTO gallery_meta (key, value) VALUES ('generation', '0');

-- One id space for panoramas and the ids ingest jobs reserve for them.
CREATE SEQUENCE panorama_ids;

-- Each image once, by sha256, as it was ingested.
CREATE TABLE images (
    sha256    TEXT PRIMARY KEY,
    extension TEXT NOT NULL,
    bytes     BYTEA NOT NULL
);

CREATE TABLE panoramas (
    id             BIGINT PRIMARY KEY,
    external_id    TEXT,
    lat            DOUBLE PRECISION,
    lon            DOUBLE PRECISION,
    heading_deg    DOUBLE PRECISION,
    captured_at    TEXT,
    width          INTEGER NOT NULL,
    height         INTEGER NOT NULL,
    image_sha256   TEXT NOT NULL REFERENCES images (sha256),
    h_coverage_deg DOUBLE PRECISION CHECK (h_coverage_deg IS NULL OR (h_coverage_deg > 0 AND h_coverage_deg <= 360)),
    v_coverage_deg DOUBLE PRECISION CHECK (v_coverage_deg IS NULL OR (v_coverage_deg > 0 AND v_coverage_deg <= 180)),
    window_count   INTEGER NOT NULL,
    -- 'ready' (searchable) or 'deleted' (a tombstone until compaction purges it)
    state          TEXT NOT NULL CHECK (state IN ('ready', 'deleted')),
    created_at     TEXT NOT NULL DEFAULT to_char(now() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"'),
    updated_at     TEXT NOT NULL DEFAULT to_char(now() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"'),
    CHECK ((lat IS NULL) = (lon IS NULL)),
    CHECK ((h_coverage_deg IS NULL) = (v_coverage_deg IS NULL))
);
CREATE UNIQUE INDEX panoramas_live_sha256 ON panoramas (image_sha256) WHERE state = 'ready';
CREATE UNIQUE INDEX panoramas_live_external_id ON panoramas (external_id) WHERE state = 'ready' AND external_id IS NOT NULL;
-- The GPS prior and the bounding-box listing read live panoramas by position.
CREATE INDEX panoramas_position ON panoramas (lat, lon) WHERE state = 'ready';

-- One row per window of a live panorama; a delete removes them (MVCC hides them from searches at
-- once, VACUUM reclaims them from the HNSW index). The ANN index is made when the first
-- descriptor fixes the dimension (see src/pgstore/ann.rs): pgvector indexes only typed columns.
CREATE TABLE windows (
    panorama_id  BIGINT NOT NULL REFERENCES panoramas (id) ON DELETE CASCADE,
    window_index INTEGER NOT NULL,
    yaw_deg      DOUBLE PRECISION NOT NULL,
    fov_deg      DOUBLE PRECISION NOT NULL,
    embedding    vector NOT NULL,
    PRIMARY KEY (panorama_id, window_index)
);

-- Uploads accepted by the admin API, waiting to be (or already) indexed. Any node takes the next
-- one with FOR UPDATE SKIP LOCKED and holds it by a lease; a node that dies lets its lease lapse.
CREATE TABLE ingest_jobs (
    id             BIGSERIAL PRIMARY KEY,
    panorama_id    BIGINT NOT NULL UNIQUE,
    state          TEXT NOT NULL CHECK (state IN ('queued', 'done', 'failed', 'cancelled')),
    external_id    TEXT,
    lat            DOUBLE PRECISION,
    lon            DOUBLE PRECISION,
    heading_deg    DOUBLE PRECISION,
    captured_at    TEXT,
    h_coverage_deg DOUBLE PRECISION,
    v_coverage_deg DOUBLE PRECISION,
    -- its image in `images` while it is queued; compaction removes images no panorama or queued job needs
    image_sha256   TEXT NOT NULL,
    error          TEXT,
    leased_until   TIMESTAMPTZ,
    created_at     TEXT NOT NULL DEFAULT to_char(now() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"'),
    updated_at     TEXT NOT NULL DEFAULT to_char(now() AT TIME ZONE 'UTC', 'YYYY-MM-DD"T"HH24:MI:SS.MS"Z"'),
    CHECK ((lat IS NULL) = (lon IS NULL))
);
CREATE INDEX ingest_jobs_queued ON ingest_jobs (id) WHERE state = 'queued';
CREATE INDEX ingest_jobs_sha256 ON ingest_jobs (image_sha256);
