//! The live panoramas of a view, by id and by place. A GPS prior or a map's bounding box reads
//! the place index, a grid of 0.01° cells (about 1.1 km of latitude), so it looks at the
//! panoramas of the cells it overlaps rather than at every panorama of the gallery.
//!
//! Both maps are persistent (`imbl`), as the rest of a snapshot, so a write copies O(log n).

use std::sync::Arc;

use super::snapshot::PanoramaRecord;
use super::store::BBox;

/// Side of a grid cell, in degrees.
const CELL_DEG: f64 = 0.01;

/// Metres in one degree of a great circle, on the sphere `geo::haversine_m` uses.
const METRES_PER_DEG: f64 = 6_371_008.8 * std::f64::consts::PI / 180.0;

type Cell = (i32, i32);

fn cell((lat, lon): (f64, f64)) -> Cell {
    ((lat / CELL_DEG).floor() as i32, (lon / CELL_DEG).floor() as i32)
}

/// Live panoramas by id, and the positioned ones by grid cell.
#[derive(Clone, Default)]
pub struct LivePanoramas {
    by_id: imbl::OrdMap<i64, Arc<PanoramaRecord>>,
    /// (cell, id) of every panorama with a position: each row of cells is one range of the set.
    by_cell: imbl::OrdSet<(Cell, i64)>,
}

impl LivePanoramas {
    pub fn insert(&mut self, record: Arc<PanoramaRecord>) {
        if let Some(old) = self.by_id.insert(record.id, Arc::clone(&record)).and_then(|old| old.position) {
            self.by_cell.remove(&(cell(old), record.id));
        }
        if let Some(position) = record.position {
            self.by_cell.insert((cell(position), record.id));
        }
    }

    pub fn remove(&mut self, id: i64) -> Option<Arc<PanoramaRecord>> {
        let old = self.by_id.remove(&id)?;
        if let Some(position) = old.position {
            self.by_cell.remove(&(cell(position), id));
        }
        Some(old)
    }

    pub fn get(&self, id: i64) -> Option<&Arc<PanoramaRecord>> {
        self.by_id.get(&id)
    }

    pub fn contains(&self, id: i64) -> bool {
        self.by_id.contains_key(&id)
    }

    pub fn len(&self) -> usize {
        self.by_id.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_id.is_empty()
    }

    /// By id.
    pub fn iter(&self) -> impl Iterator<Item = &Arc<PanoramaRecord>> {
        self.by_id.values()
    }

    /// Panoramas in the cells `bbox` overlaps (a superset of those inside it), in no set order.
    fn in_cells(&self, bbox: BBox) -> impl Iterator<Item = &Arc<PanoramaRecord>> {
        // Clamped to the globe, so a wild box cannot make billions of rows.
        let corner = |lat: f64, lon: f64| cell((lat.clamp(-90.0, 90.0), lon.clamp(-180.0, 180.0)));
        let (low, high) = (corner(bbox.min_lat, bbox.min_lon), corner(bbox.max_lat, bbox.max_lon));
        // An inverted box (min above max) reads no row.
        let last_row = if low.1 <= high.1 { high.0 } else { low.0 - 1 };
        (low.0..=last_row)
            .flat_map(move |row| self.by_cell.range(((row, low.1), i64::MIN)..=((row, high.1), i64::MAX)))
            .filter_map(|(_, id)| self.by_id.get(id))
    }

    /// Windows of every live panorama.
    pub fn window_count(&self) -> usize {
        self.by_id.values().map(|p| p.windows.count() as usize).sum()
    }

    /// Panoramas inside `bbox` (every one when None), by id, at most `limit`: `StoreView::panoramas_in`.
    pub fn listed(&self, bbox: Option<BBox>, limit: usize) -> Vec<&Arc<PanoramaRecord>> {
        match bbox {
            Some(bbox) => self.inside(bbox, limit),
            None => self.iter().take(limit).collect(),
        }
    }

    /// Positioned panoramas inside `bbox`, by id, at most `limit`.
    pub fn inside(&self, bbox: BBox, limit: usize) -> Vec<&Arc<PanoramaRecord>> {
        let mut found: Vec<_> =
            self.in_cells(bbox).filter(|p| p.position.is_some_and(|at| bbox.contains(at))).collect();
        found.sort_by_key(|p| p.id);
        found.truncate(limit);
        found
    }

    /// Positioned panoramas within `radius_m` (haversine) of `center`, by id.
    pub fn near(&self, center: (f64, f64), radius_m: f64) -> Vec<&Arc<PanoramaRecord>> {
        let within =
            |p: &&Arc<PanoramaRecord>| p.position.is_some_and(|at| crate::geo::haversine_m(at, center) <= radius_m);
        let mut found: Vec<_> =
            bounding_boxes(center, radius_m).into_iter().flat_map(|b| self.in_cells(b)).filter(within).collect();
        found.sort_by_key(|p| p.id);
        found.dedup_by_key(|p| p.id);
        found
    }
}

/// Boxes that hold every point within `radius_m` of `center`: one, or two where the circle
/// crosses the antimeridian. The longitude half-width is asin(sin r / cos lat) (Matuschek's bound);
/// a circle over a pole takes every longitude.
pub(crate) fn bounding_boxes((lat, lon): (f64, f64), radius_m: f64) -> Vec<BBox> {
    // A hair wider than the bound, for rounding; the exact distance filter follows.
    let dlat = radius_m / METRES_PER_DEG + 1e-9;
    let (min_lat, max_lat) = (lat - dlat, lat + dlat);
    if min_lat <= -90.0 || max_lat >= 90.0 {
        return vec![BBox { min_lat: min_lat.max(-90.0), min_lon: -180.0, max_lat: max_lat.min(90.0), max_lon: 180.0 }];
    }
    let r = (radius_m / METRES_PER_DEG).to_radians();
    let dlon = (r.sin() / lat.to_radians().cos()).min(1.0).asin().to_degrees() + 1e-9;
    let (min_lon, max_lon) = (lon - dlon, lon + dlon);
    let span = |min_lon: f64, max_lon: f64| BBox { min_lat, min_lon, max_lat, max_lon };
    if dlon >= 180.0 {
        vec![span(-180.0, 180.0)]
    } else if min_lon < -180.0 {
        vec![span(-180.0, max_lon), span(min_lon + 360.0, 180.0)]
    } else if max_lon > 180.0 {
        vec![span(min_lon, 180.0), span(-180.0, max_lon - 360.0)]
    } else {
        vec![span(min_lon, max_lon)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gallery::WindowSpan;
    use crate::rng::Rng;

    fn record(id: i64, position: Option<(f64, f64)>) -> Arc<PanoramaRecord> {
        Arc::new(PanoramaRecord {
            id,
            external_id: None,
            position,
            heading_deg: None,
            captured_at: None,
            width: 2,
            height: 1,
            image_sha256: String::new(),
            image_path: String::new(),
            coverage: None,
            created_at: String::new(),
            updated_at: String::new(),
            windows: WindowSpan::Head { count: 1 },
        })
    }

    fn ids(records: Vec<&Arc<PanoramaRecord>>) -> Vec<i64> {
        records.iter().map(|p| p.id).collect()
    }

    /// Clusters (a city, the antimeridian, a pole) and scattered panoramas.
    fn gallery(rng: &mut Rng) -> LivePanoramas {
        let mut live = LivePanoramas::default();
        let centres = [(48.58, 7.75), (-16.5, 179.995), (89.99, 10.0), (0.0, 0.0)];
        for id in 0..4000 {
            let position = match id % 5 {
                4 => Some((rng.uniform(-90.0, 90.0), rng.uniform(-180.0, 180.0))),
                c => {
                    let (lat, lon) = centres[c as usize];
                    let lat = (lat + rng.uniform(-0.02, 0.02)).clamp(-90.0, 90.0);
                    let lon = lon + rng.uniform(-0.02, 0.02);
                    Some((lat, if lon > 180.0 { lon - 360.0 } else { lon }))
                }
            };
            live.insert(record(id, if id % 97 == 0 { None } else { position }));
        }
        live
    }

    #[test]
    fn near_finds_exactly_what_a_full_scan_finds() {
        let mut rng = Rng::new(3);
        let live = gallery(&mut rng);
        let centres = [(48.58, 7.75), (-16.5, -179.999), (-16.5, 179.999), (89.995, -170.0), (0.0, 0.0)];
        for (i, &center) in centres.iter().enumerate() {
            for radius_m in [1.0, 50.0, 400.0, 2_500.0, 50_000.0] {
                let scan: Vec<i64> = live
                    .iter()
                    .filter(|p| p.position.is_some_and(|at| crate::geo::haversine_m(at, center) <= radius_m))
                    .map(|p| p.id)
                    .collect();
                assert_eq!(ids(live.near(center, radius_m)), scan, "centre {i}, {radius_m} m");
            }
        }
    }

    #[test]
    fn a_prior_reads_only_the_cells_it_overlaps() {
        let mut rng = Rng::new(4);
        let live = gallery(&mut rng);
        // 800 panoramas lie within about 2 km of the city's centre; 100 m covers a few cells.
        let looked_at: usize = bounding_boxes((48.58, 7.75), 100.0).into_iter().map(|b| live.in_cells(b).count()).sum();
        assert!(looked_at < 200, "{looked_at} of {} panoramas looked at", live.len());
        assert!(!live.near((48.58, 7.75), 100.0).is_empty());
    }

    #[test]
    fn moves_and_removals_leave_no_stale_cell() {
        let mut live = LivePanoramas::default();
        live.insert(record(1, Some((10.0, 20.0))));
        live.insert(record(1, Some((-10.0, -20.0))));
        live.insert(record(2, None));
        assert!(live.near((10.0, 20.0), 1000.0).is_empty());
        assert_eq!(ids(live.near((-10.0, -20.0), 1000.0)), [1]);
        let everywhere = BBox { min_lat: -90.0, min_lon: -180.0, max_lat: 90.0, max_lon: 180.0 };
        assert_eq!(ids(live.inside(everywhere, 10)), [1]);
        let inverted = BBox { min_lat: -90.0, min_lon: 10.0, max_lat: 90.0, max_lon: -10.0 };
        let wild = BBox { min_lat: -1e12, min_lon: -1e12, max_lat: 1e12, max_lon: 1e12 };
        assert!(live.inside(inverted, 10).is_empty());
        assert_eq!(ids(live.inside(wild, 10)), [1]);
        assert_eq!(live.remove(1).map(|p| p.id), Some(1));
        assert!(live.inside(everywhere, 10).is_empty());
        assert_eq!((live.len(), live.by_cell.len()), (1, 0));
    }
}
