-- Checksums of each sealed segment's files, checked before they are trusted at start-up: a
-- truncated or flipped file is refused rather than searched. NULL in a gallery sealed before this
-- migration; the next writer to open it records them.
ALTER TABLE segments ADD COLUMN file_sha256 TEXT;
-- sha256 over the graph directory's files (`ann.hnsw.graph`, then `ann.hnsw.data`).
ALTER TABLE segments ADD COLUMN ann_sha256 TEXT;
