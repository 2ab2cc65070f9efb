//! PanoVPR's window-based triplet loss. A perspective query matches a panorama at its best window,
//! so the distance from a query q to a panorama y is d(q, y) = min over windows w of ||q - y[w]||,
//! and a query with its positive p and hard negatives n_i costs Σ_i max(d(q, p) - d(q, n_i) + m, 0).

use candle_core::{D, Tensor};

/// The paper's margin.
pub const DEFAULT_MARGIN: f64 = 0.1;

/// d(q, y) for every query and every panorama: `queries` [B, d], `windows` [P, W, d] → [B, P].
///
/// The squared distance is expanded as ||q||² + ||y||² - 2 q·y so one matrix product serves the
/// whole batch; it is floored just above zero before the square root, whose gradient is infinite
/// at zero. The minimum passes its gradient to the argmin window only (ties share it).
pub fn window_distances(queries: &Tensor, windows: &Tensor) -> candle_core::Result<Tensor> {
    every_window_distance(queries, windows)?.min(D::Minus1)
}

/// ||q - y[w]|| for every query, panorama and window: `queries` [B, d], `windows` [P, W, d] →
/// [B, P, W]. Its argmin over the last axis is each pair's nearest window.
pub fn every_window_distance(queries: &Tensor, windows: &Tensor) -> candle_core::Result<Tensor> {
    let (panoramas, per, dim) = windows.dims3()?;
    let batch = queries.dim(0)?;
    let flat = windows.reshape((panoramas * per, dim))?;
    let dots = queries.matmul(&flat.t()?)?;
    let query_norms = queries.sqr()?.sum_keepdim(1)?;
    let window_norms = flat.sqr()?.sum(1)?.unsqueeze(0)?;
    let squared = query_norms.broadcast_add(&window_norms)?.sub(&(dots * 2.0)?)?;
    squared.maximum(1e-12)?.sqrt()?.reshape((batch, panoramas, per))
}

/// ||q_b - y[b, m]|| for each query and its own rows: `queries` [B, d], `rows` [B, M, d] → [B, M].
///
/// A training step gives each query its panoramas' nearest windows only (found first without a
/// graph): d(q, y) is the distance to that window, and the minimum's gradient reaches no other, so
/// the loss and its gradient are those of [`window_distances`] while the trainable part runs on
/// one window per panorama instead of all of them.
pub fn pair_distances(queries: &Tensor, rows: &Tensor) -> candle_core::Result<Tensor> {
    let diff = rows.broadcast_sub(&queries.unsqueeze(1)?)?;
    diff.sqr()?.sum(D::Minus1)?.maximum(1e-12)?.sqrt()
}

/// The loss of a batch and what it is made of.
pub struct TripletLoss {
    /// Σ_i max(d(q, p) - d(q, n_i) + m, 0) per query: [B].
    pub per_query: Tensor,
    /// The hinge of each (query, negative) pair: [B, K]; a pair is active where it is above zero.
    pub hinges: Tensor,
}

impl TripletLoss {
    /// The batch's loss: the mean over its queries of their summed hinges.
    pub fn mean(&self) -> candle_core::Result<Tensor> {
        self.per_query.mean_all()
    }

    /// How many (query, negative) pairs still violate the margin.
    pub fn active(&self) -> candle_core::Result<usize> {
        let values = self.hinges.flatten_all()?.to_vec1::<f32>()?;
        Ok(values.iter().filter(|&&h| h > 0.0).count())
    }
}

/// The loss from window distances [B, P] (see [`window_distances`]), each query's positive
/// panorama (`positive` [B], u32 column of `distances`) and its negatives (`negatives` [B, K]).
pub fn triplet_loss(
    distances: &Tensor,
    positive: &Tensor,
    negatives: &Tensor,
    margin: f64,
) -> candle_core::Result<TripletLoss> {
    let to_positive = distances.gather(&positive.unsqueeze(1)?.contiguous()?, 1)?;
    let to_negatives = distances.gather(&negatives.contiguous()?, 1)?;
    let hinges = (to_positive.broadcast_sub(&to_negatives)? + margin)?.relu()?;
    Ok(TripletLoss { per_query: hinges.sum(1)?, hinges })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn euclid(a: &[f32], b: &[f32]) -> f32 {
        a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt()
    }

    #[test]
    fn the_distance_to_a_panorama_is_the_distance_to_its_nearest_window() {
        let dev = Device::Cpu;
        // Two panoramas of three 2-d windows; the query is nearest window 2 of panorama 0 and
        // window 0 of panorama 1.
        let windows = [[[0.0f32, 5.0], [3.0, 3.0], [1.0, 0.5]], [[-1.0, 0.0], [4.0, 4.0], [0.0, -6.0]]];
        let q = [1.0f32, 0.0];
        let w = Tensor::new(&windows, &dev).unwrap();
        let d = window_distances(&Tensor::new(&[q], &dev).unwrap(), &w).unwrap().to_vec2::<f32>().unwrap();
        for (p, pano) in windows.iter().enumerate() {
            let want = pano.iter().map(|y| euclid(&q, y)).fold(f32::INFINITY, f32::min);
            assert!((d[0][p] - want).abs() < 1e-5, "panorama {p}: {} against {want}", d[0][p]);
        }
        assert!((d[0][0] - 0.5).abs() < 1e-5 && (d[0][1] - 2.0).abs() < 1e-5, "{d:?}");
    }

    #[test]
    fn the_nearest_windows_alone_give_the_same_loss_and_gradient() {
        let dev = Device::Cpu;
        let windows = candle_core::Var::new(
            &[[[0.0f32, 1.0], [0.9, 0.1], [0.2, 0.2]], [[-1.0, 0.0], [0.0, -1.0], [0.5, 0.5]]],
            &dev,
        )
        .unwrap();
        let q = Tensor::new(&[[1.0f32, 0.0], [0.1, 1.0]], &dev).unwrap();
        let positive = Tensor::new(&[0u32, 1], &dev).unwrap();
        let negatives = Tensor::new(&[[1u32], [0]], &dev).unwrap();
        let full = window_distances(&q, windows.as_tensor()).unwrap();
        let full_loss = triplet_loss(&full, &positive, &negatives, 5.0).unwrap().mean().unwrap();
        let full_grad = full_loss.backward().unwrap().get(windows.as_tensor()).unwrap().to_vec3::<f32>().unwrap();
        // The nearest windows, found without a graph, then gathered: positive first, then negative.
        let nearest = every_window_distance(&q, &windows.as_tensor().detach()).unwrap().argmin(D::Minus1).unwrap();
        let nearest = nearest.to_vec2::<u32>().unwrap();
        assert_eq!(nearest, [[1, 2], [0, 2]]);
        let flat = windows.as_tensor().reshape((6, 2)).unwrap();
        let rows: Vec<u32> = vec![nearest[0][0], 3 + nearest[0][1], 3 + nearest[1][1], nearest[1][0]];
        let chosen = flat.index_select(&Tensor::new(rows.as_slice(), &dev).unwrap(), 0).unwrap().reshape((2, 2, 2));
        let pairs = pair_distances(&q, &chosen.unwrap()).unwrap();
        let first = Tensor::new(&[0u32, 0], &dev).unwrap();
        let rest = Tensor::new(&[[1u32], [1]], &dev).unwrap();
        let pair_loss = triplet_loss(&pairs, &first, &rest, 5.0).unwrap().mean().unwrap();
        let (a, b) = (full_loss.to_scalar::<f32>().unwrap(), pair_loss.to_scalar::<f32>().unwrap());
        assert!((a - b).abs() < 1e-6, "{a} against {b}");
        let pair_grad = pair_loss.backward().unwrap().get(windows.as_tensor()).unwrap().to_vec3::<f32>().unwrap();
        for (x, y) in full_grad.iter().flatten().flatten().zip(pair_grad.iter().flatten().flatten()) {
            assert!((x - y).abs() < 1e-5, "{full_grad:?} against {pair_grad:?}");
        }
    }

    #[test]
    fn the_loss_is_the_summed_hinge_over_negatives_with_the_margin() {
        let dev = Device::Cpu;
        // d(q, ·) for two queries over four panoramas.
        let d = Tensor::new(&[[0.5f32, 0.55, 0.9, 0.3], [1.0, 0.2, 0.25, 1.5]], &dev).unwrap();
        let positive = Tensor::new(&[0u32, 1], &dev).unwrap();
        let negatives = Tensor::new(&[[1u32, 2, 3], [0, 2, 3]], &dev).unwrap();
        let loss = triplet_loss(&d, &positive, &negatives, DEFAULT_MARGIN).unwrap();
        // Query 0: max(0.5-0.55+0.1, 0) + max(0.5-0.9+0.1, 0) + max(0.5-0.3+0.1, 0) = 0.05 + 0 + 0.3.
        // Query 1: max(0.2-1.0+0.1, 0) + max(0.2-0.25+0.1, 0) + max(0.2-1.5+0.1, 0) = 0 + 0.05 + 0.
        let per = loss.per_query.to_vec1::<f32>().unwrap();
        assert!((per[0] - 0.35).abs() < 1e-6 && (per[1] - 0.05).abs() < 1e-6, "{per:?}");
        assert_eq!(loss.active().unwrap(), 3);
        assert!((loss.mean().unwrap().to_scalar::<f32>().unwrap() - 0.2).abs() < 1e-6);
        let wide = triplet_loss(&d, &positive, &negatives, 1.0).unwrap().per_query.to_vec1::<f32>().unwrap();
        assert!((wide[0] - (0.95 + 0.6 + 1.2)).abs() < 1e-5, "the margin enters every hinge: {wide:?}");
    }

    #[test]
    fn the_gradient_flows_through_the_argmin_window_only() {
        let dev = Device::Cpu;
        let windows = candle_core::Var::new(&[[[0.0f32, 1.0], [0.9, 0.1]], [[-1.0, 0.0], [0.0, -1.0]]], &dev).unwrap();
        let q = Tensor::new(&[[1.0f32, 0.0]], &dev).unwrap();
        let d = window_distances(&q, windows.as_tensor()).unwrap();
        let loss = triplet_loss(&d, &Tensor::new(&[0u32], &dev).unwrap(), &Tensor::new(&[[1u32]], &dev).unwrap(), 5.0)
            .unwrap()
            .mean()
            .unwrap();
        let grads = loss.backward().unwrap();
        let g = grads.get(windows.as_tensor()).unwrap().to_vec3::<f32>().unwrap();
        assert_eq!(g[0][0], [0.0, 0.0], "window 0 of the positive is not its nearest");
        assert!(g[0][1].iter().any(|v| v.abs() > 1e-3), "the positive's nearest window learns");
        assert!(g[1].iter().flatten().filter(|v| v.abs() > 1e-6).count() == 2, "one negative window: {g:?}");
    }
}
