//! Geodesy: great-circle distances and UTM to WGS84, for GPS priors and dataset coordinates.

use anyhow::{Context, bail};

const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Whether `(lat, lon)` is a WGS84 position: latitude in [-90, 90], longitude in [-180, 180].
pub fn is_wgs84((lat, lon): (f64, f64)) -> bool {
    (-90.0..=90.0).contains(&lat) && (-180.0..=180.0).contains(&lon)
}

/// The haversine distance in metres between two WGS84 points given in degrees.
pub fn haversine_m((lat1, lon1): (f64, f64), (lat2, lon2): (f64, f64)) -> f64 {
    let (p1, p2) = (lat1.to_radians(), lat2.to_radians());
    let dp = p2 - p1;
    let dl = (lon2 - lon1).to_radians();
    let a = (dp / 2.0).sin().powi(2) + p1.cos() * p2.cos() * (dl / 2.0).sin().powi(2);
    2.0 * EARTH_RADIUS_M * a.sqrt().asin()
}

/// A UTM zone, e.g. `17T` or `17N` (north) and `33S`-style latitude bands, or `17north`/`17south`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UtmZone {
    pub number: u8,
    pub north: bool,
}

impl UtmZone {
    /// Parses `17T`, `17north` or `17south`. A single letter is a latitude band: C-M are southern,
    /// N-X northern (so `33S` is band S, in the north).
    pub fn parse(text: &str) -> anyhow::Result<Self> {
        let digits: String = text.chars().take_while(|c| c.is_ascii_digit()).collect();
        let number: u8 = digits.parse().with_context(|| format!("UTM zone {text:?} has no zone number"))?;
        if !(1..=60).contains(&number) {
            bail!("UTM zone number must be 1-60, got {number}");
        }
        let rest = text[digits.len()..].to_ascii_lowercase();
        let north = match rest.as_str() {
            "north" | "n" => true,
            "south" => false,
            band if band.len() == 1 => {
                let c = band.chars().next().expect("one char");
                if !('c'..='x').contains(&c) || c == 'i' || c == 'o' {
                    bail!("UTM latitude band {c:?} is not C-X");
                }
                c >= 'n'
            }
            _ => bail!("UTM zone {text:?} must look like 17T, 17north or 17south"),
        };
        Ok(Self { number, north })
    }
}

/// Converts UTM easting/northing in metres to WGS84 (lat, lon) in degrees (Snyder's series).
pub fn utm_to_wgs84(zone: UtmZone, easting: f64, northing: f64) -> (f64, f64) {
    let a = 6_378_137.0_f64;
    let f: f64 = 1.0 / 298.257_223_563;
    let k0: f64 = 0.9996;
    let e2 = f * (2.0 - f);
    let ep2 = e2 / (1.0 - e2);
    let x = easting - 500_000.0;
    let y = if zone.north { northing } else { northing - 10_000_000.0 };
    let m = y / k0;
    let mu = m / (a * (1.0 - e2 / 4.0 - 3.0 * e2 * e2 / 64.0 - 5.0 * e2.powi(3) / 256.0));
    let e1 = (1.0 - (1.0 - e2).sqrt()) / (1.0 + (1.0 - e2).sqrt());
    let phi1 = mu
        + (3.0 * e1 / 2.0 - 27.0 * e1.powi(3) / 32.0) * (2.0 * mu).sin()
        + (21.0 * e1 * e1 / 16.0 - 55.0 * e1.powi(4) / 32.0) * (4.0 * mu).sin()
        + (151.0 * e1.powi(3) / 96.0) * (6.0 * mu).sin()
        + (1097.0 * e1.powi(4) / 512.0) * (8.0 * mu).sin();
    let (sin1, cos1, tan1) = (phi1.sin(), phi1.cos(), phi1.tan());
    let n1 = a / (1.0 - e2 * sin1 * sin1).sqrt();
    let t1 = tan1 * tan1;
    let c1 = ep2 * cos1 * cos1;
    let r1 = a * (1.0 - e2) / (1.0 - e2 * sin1 * sin1).powf(1.5);
    let d = x / (n1 * k0);
    let lat = phi1
        - (n1 * tan1 / r1)
            * (d * d / 2.0 - (5.0 + 3.0 * t1 + 10.0 * c1 - 4.0 * c1 * c1 - 9.0 * ep2) * d.powi(4) / 24.0
                + (61.0 + 90.0 * t1 + 298.0 * c1 + 45.0 * t1 * t1 - 252.0 * ep2 - 3.0 * c1 * c1) * d.powi(6) / 720.0);
    let lon0 = (f64::from(zone.number) - 1.0) * 6.0 - 180.0 + 3.0;
    let lon = lon0.to_radians()
        + (d - (1.0 + 2.0 * t1 + c1) * d.powi(3) / 6.0
            + (5.0 - 2.0 * c1 + 28.0 * t1 - 3.0 * c1 * c1 + 8.0 * ep2 + 24.0 * t1 * t1) * d.powi(5) / 120.0)
            / cos1;
    (lat.to_degrees(), lon.to_degrees())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn haversine_of_one_degree_of_latitude() {
        let d = haversine_m((0.0, 0.0), (1.0, 0.0));
        assert!((d - 111_195.0).abs() < 10.0, "{d}");
        assert_eq!(haversine_m((48.8, 2.3), (48.8, 2.3)), 0.0);
    }

    #[test]
    fn utm_converts_known_points() {
        // Reference values from pyproj (EPSG:32617 -> EPSG:4326), to 1e-6 degrees.
        let (lat, lon) = utm_to_wgs84(UtmZone::parse("17T").unwrap(), 584_810.0, 4_477_300.0);
        assert!((lat - 40.442_028).abs() < 1e-6 && (lon + 79.999_970).abs() < 1e-6, "{lat} {lon}");
        // The central meridian at the equator.
        let (lat, lon) = utm_to_wgs84(UtmZone { number: 31, north: true }, 500_000.0, 0.0);
        assert!(lat.abs() < 1e-9 && (lon - 3.0).abs() < 1e-9, "{lat} {lon}");
        // Southern hemisphere, Sydney (pyproj, EPSG:32756).
        let (lat, lon) = utm_to_wgs84(UtmZone::parse("56H").unwrap(), 334_370.0, 6_250_940.0);
        assert!((lat + 33.868_875).abs() < 1e-6 && (lon - 151.209_313).abs() < 1e-6, "{lat} {lon}");
    }

    #[test]
    fn utm_zones_parse() {
        assert_eq!(UtmZone::parse("17T").unwrap(), UtmZone { number: 17, north: true });
        assert_eq!(UtmZone::parse("17south").unwrap(), UtmZone { number: 17, north: false });
        assert!(UtmZone::parse("61N").is_err());
        assert!(UtmZone::parse("T17").is_err());
    }
}
