-- One catalog row per sealed panorama instead of one per window: a sealed panorama's windows are a
-- contiguous row range of one segment, in window order, so the range and the windows' angles are
-- all the catalog needs. `windows` keeps only the head's windows (descriptors inline).
CREATE TABLE sealed_panoramas (
    panorama_id INTEGER PRIMARY KEY REFERENCES panoramas (id) ON DELETE CASCADE,
    segment_id  INTEGER NOT NULL REFERENCES segments (id),
    first_row   INTEGER NOT NULL CHECK (first_row >= 0),
    row_count   INTEGER NOT NULL CHECK (row_count > 0),
    -- [[window_index, yaw_deg, fov_deg], ...] in row order
    windows     TEXT NOT NULL CHECK (json_valid(windows) AND json_array_length(windows) = row_count)
);
CREATE INDEX sealed_panoramas_segment ON sealed_panoramas (segment_id, first_row);

-- Carry sealed windows over. Only a panorama whose windows already form one contiguous range of one
-- segment, in window order, is collapsed; any other stays in `windows`, where opening the gallery
-- reports it as inconsistent (as it did before this migration) and `gallery repair` re-encodes it.
INSERT INTO sealed_panoramas (panorama_id, segment_id, first_row, row_count, windows)
SELECT panorama_id, min(segment_id), min(row), count(*),
       -- printf's 17 significant digits round-trip every f64 (json_array keeps only 15)
       '[' || group_concat('[' || window_index || ',' || printf('%!.17g', yaw_deg) || ',' ||
                           printf('%!.17g', fov_deg) || ']', ',' ORDER BY row) || ']'
FROM windows
WHERE segment_id IS NOT NULL
GROUP BY panorama_id
HAVING count(DISTINCT segment_id) = 1
   AND max(row) - min(row) + 1 = count(*)
   AND NOT EXISTS (SELECT 1 FROM windows h WHERE h.panorama_id = windows.panorama_id AND h.segment_id IS NULL)
   AND NOT EXISTS (SELECT 1 FROM windows a JOIN windows b ON b.panorama_id = a.panorama_id
                   WHERE a.panorama_id = windows.panorama_id AND a.row < b.row AND a.window_index > b.window_index);

DELETE FROM windows WHERE panorama_id IN (SELECT panorama_id FROM sealed_panoramas);
