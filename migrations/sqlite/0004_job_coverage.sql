-- The coverage an upload declares (as panoramas' columns in 0002), carried by its job to the
-- indexer. NULL (both) means a full 2:1 panorama.
ALTER TABLE ingest_jobs ADD COLUMN h_coverage_deg REAL
    CHECK (h_coverage_deg IS NULL OR (h_coverage_deg > 0 AND h_coverage_deg <= 360));
ALTER TABLE ingest_jobs ADD COLUMN v_coverage_deg REAL
    CHECK ((v_coverage_deg IS NULL) = (h_coverage_deg IS NULL)
           AND (v_coverage_deg IS NULL OR (v_coverage_deg > 0 AND v_coverage_deg <= 180)));
