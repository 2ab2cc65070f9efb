-- The gallery catalog: what is indexed, where its descriptors live, and how it was built.
-- SQLite is the single source of truth: a file on disk that no row names is garbage from a crash.

CREATE TABLE gallery_meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);

CREATE TABLE panoramas (
    id           INTEGER PRIMARY KEY,
    external_id  TEXT,
    lat          REAL,
    lon          REAL,
    heading_deg  REAL,
    captured_at  TEXT,
    width        INTEGER NOT NULL,
    height       INTEGER NOT NULL,
    image_sha256 TEXT NOT NULL,
    -- relative to the gallery directory
    image_path   TEXT NOT NULL,
    -- 'ready' (searchable) or 'deleted' (a tombstone until compaction purges it)
    state        TEXT NOT NULL CHECK (state IN ('ready', 'deleted')),
    created_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    updated_at   TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now')),
    CHECK ((lat IS NULL) = (lon IS NULL))
);
-- A live image and a live external id are unique; tombstones may repeat them.
CREATE UNIQUE INDEX panoramas_live_sha256 ON panoramas (image_sha256) WHERE state = 'ready';
CREATE UNIQUE INDEX panoramas_live_external_id ON panoramas (external_id) WHERE state = 'ready' AND external_id IS NOT NULL;
CREATE INDEX panoramas_position ON panoramas (lat, lon);

-- Sealed, immutable descriptor segments (gallery/segments/*.seg) and their HNSW dumps.
CREATE TABLE segments (
    id         INTEGER PRIMARY KEY,
    file       TEXT NOT NULL UNIQUE,
    ann_dir    TEXT,
    row_count  INTEGER NOT NULL,
    created_at TEXT NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))
);

-- One row per window. A window lives either in the mutable head (its descriptor inline) or in a
-- sealed segment (segment_id, row); never both.
CREATE TABLE windows (
    panorama_id  INTEGER NOT NULL REFERENCES panoramas (id) ON DELETE CASCADE,
    window_index INTEGER NOT NULL,
    yaw_deg      REAL NOT NULL,
    fov_deg      REAL NOT NULL,
    segment_id   INTEGER REFERENCES segments (id),
    row          INTEGER,
    descriptor   BLOB,
    PRIMARY KEY (panorama_id, window_index),
    CHECK ((segment_id IS NULL) = (row IS NULL)),
    CHECK ((segment_id IS NULL) = (descriptor IS NOT NULL))
);
CREATE INDEX windows_segment_row ON windows (segment_id, row);
