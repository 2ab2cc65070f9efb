-- Each live panorama's local features for re-ranking: one blob of the gallery's layout
-- (`gallery_meta` key `local_layout`; the format is in src/gallery/local.rs), written in the
-- transaction that adds the panorama and removed with its windows. Re-ranking reads a window at a
-- time with substring(); EXTERNAL keeps the blob uncompressed out of line, so that reads only the
-- pages of the window asked.
CREATE TABLE local_features (
    panorama_id BIGINT PRIMARY KEY REFERENCES panoramas (id) ON DELETE CASCADE,
    blob        BYTEA NOT NULL
);
ALTER TABLE local_features ALTER COLUMN blob SET STORAGE EXTERNAL;
