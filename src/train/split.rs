//! The validation split, by place: panoramas within the negative distance of each other (chained)
//! are one place, a panorama without GPS is a place of its own, and whole places are held apart,
//! so no validation query has a training panorama of its own place to lean on.

use super::mining::PanoramaPlace;
use crate::geo;
use crate::rng::Rng;

/// Each panorama's place (a component of the "within `radius_m`" graph), numbered from 0.
pub fn places(panoramas: &[PanoramaPlace], radius_m: f64) -> Vec<usize> {
    let mut parent: Vec<usize> = (0..panoramas.len()).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for i in 0..panoramas.len() {
        for j in i + 1..panoramas.len() {
            if let (Some(a), Some(b)) = (panoramas[i].position, panoramas[j].position)
                && geo::haversine_m(a, b) <= radius_m
            {
                let (ri, rj) = (root(&mut parent, i), root(&mut parent, j));
                parent[ri.max(rj)] = ri.min(rj);
            }
        }
    }
    let mut numbers = vec![usize::MAX; panoramas.len()];
    let mut next = 0;
    (0..panoramas.len())
        .map(|i| {
            let r = root(&mut parent, i);
            if numbers[r] == usize::MAX {
                numbers[r] = next;
                next += 1;
            }
            numbers[r]
        })
        .collect()
}

/// Which panoramas are held out for validation: whole places, drawn in a seeded order until at
/// least `fraction` of the panoramas are held out (none for a fraction of 0).
pub fn validation_panoramas(place_of: &[usize], fraction: f64, seed: u64) -> Vec<bool> {
    let count = place_of.iter().max().map_or(0, |m| m + 1);
    let mut order: Vec<usize> = (0..count).collect();
    let mut rng = Rng::new(seed);
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let target = (fraction * place_of.len() as f64).ceil() as usize;
    let mut held = vec![false; count];
    let mut taken = 0;
    for place in order {
        if taken >= target {
            break;
        }
        held[place] = true;
        taken += place_of.iter().filter(|&&p| p == place).count();
    }
    place_of.iter().map(|&p| held[p]).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_share_a_place_and_are_held_out_together() {
        let at = |lat: f64| PanoramaPlace { external_id: None, position: Some((lat, 7.0)) };
        // 0-1-2 chained 18 m apart (1 m ≈ 9e-6°), 3 far away, 4 without GPS.
        let panoramas =
            vec![at(48.0), at(48.0 + 18.0 * 9e-6), at(48.0 + 36.0 * 9e-6), at(49.0), PanoramaPlace::default()];
        let place = places(&panoramas, 25.0);
        assert_eq!(place, vec![0, 0, 0, 1, 2]);
        for seed in 0..20 {
            let held = validation_panoramas(&place, 0.2, seed);
            assert!(held[0] == held[1] && held[1] == held[2], "seed {seed}: {held:?}");
            assert!(held.iter().any(|&h| h), "20 % of 5 is at least one panorama");
        }
        assert!(validation_panoramas(&place, 0.0, 1).iter().all(|&h| !h));
    }
}
