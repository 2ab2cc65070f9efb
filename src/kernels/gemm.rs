//! The one matrix product every layer calls: a raw core over strided pointers, for callers whose
//! outputs interleave across threads (attention heads writing their columns of shared rows), and
//! a checked wrapper over slices for everyone else. Both go to the `gemm` crate, which picks its
//! own instruction set at run time.

pub(crate) use gemm::Parallelism;

/// A read-only strided view: element (r, c) at `ptr + r * row_stride + c * col_stride`.
#[derive(Clone, Copy)]
pub(crate) struct RawMatrix {
    pub ptr: *const f32,
    pub row_stride: usize,
    pub col_stride: usize,
}

/// The writable counterpart of [`RawMatrix`].
#[derive(Clone, Copy)]
pub(crate) struct RawMatrixMut {
    pub ptr: *mut f32,
    pub row_stride: usize,
    pub col_stride: usize,
}

/// `dst = lhs · rhs`, or `dst += lhs · rhs` with `accumulate`, for an [m, k] lhs and a [k, n]
/// rhs. `parallelism` is gemm's own threading: `None` for callers that parallelise over images,
/// heads or row bands themselves, which keeps each thread's working set in its own cache.
///
/// # Safety
/// Every element the shapes and strides address must be in bounds; `dst` must not overlap the
/// inputs, nor be written by anyone else meanwhile.
pub(crate) unsafe fn matmul_raw(
    dst: RawMatrixMut,
    lhs: RawMatrix,
    rhs: RawMatrix,
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
    parallelism: Parallelism,
) {
    // SAFETY: forwarded from the caller's contract. With `read_dst` false gemm ignores alpha and
    // only writes dst.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.ptr,
            dst.col_stride as isize,
            dst.row_stride as isize,
            accumulate,
            lhs.ptr,
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.ptr,
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        )
    }
}

/// A strided matrix over a slice: element (r, c) at `data[r * row_stride + c * col_stride]`.
#[derive(Clone, Copy)]
pub(crate) struct Matrix<'a> {
    pub data: &'a [f32],
    pub row_stride: usize,
    pub col_stride: usize,
}

/// The writable counterpart of [`Matrix`].
pub(crate) struct MatrixMut<'a> {
    pub data: &'a mut [f32],
    pub row_stride: usize,
    pub col_stride: usize,
}

/// Whether a `rows` x `cols` matrix with these strides lies inside a slice of `len` elements.
fn fits(len: usize, (rows, cols): (usize, usize), row_stride: usize, col_stride: usize) -> bool {
    rows == 0 || cols == 0 || (rows - 1) * row_stride + (cols - 1) * col_stride < len
}

/// [`matmul_raw`] over slices, with the bounds checked: panics if a view does not fit its slice.
pub(crate) fn matmul(
    dst: MatrixMut,
    lhs: Matrix,
    rhs: Matrix,
    (m, n, k): (usize, usize, usize),
    accumulate: bool,
    parallelism: Parallelism,
) {
    assert!(fits(dst.data.len(), (m, n), dst.row_stride, dst.col_stride), "matmul dst out of bounds");
    assert!(fits(lhs.data.len(), (m, k), lhs.row_stride, lhs.col_stride), "matmul lhs out of bounds");
    assert!(fits(rhs.data.len(), (k, n), rhs.row_stride, rhs.col_stride), "matmul rhs out of bounds");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        // An empty sum; gemm's kernels assume k > 0.
        if !accumulate {
            for r in 0..m {
                for c in 0..n {
                    dst.data[r * dst.row_stride + c * dst.col_stride] = 0.0;
                }
            }
        }
        return;
    }
    let raw_dst = RawMatrixMut { ptr: dst.data.as_mut_ptr(), row_stride: dst.row_stride, col_stride: dst.col_stride };
    let raw = |m: &Matrix| RawMatrix { ptr: m.data.as_ptr(), row_stride: m.row_stride, col_stride: m.col_stride };
    // SAFETY: the asserts keep every element the three views address inside their slices, and
    // `dst`'s exclusive borrow keeps it apart from the inputs and from other writers.
    unsafe { matmul_raw(raw_dst, raw(&lhs), raw(&rhs), (m, n, k), accumulate, parallelism) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn random(rng: &mut Rng, len: usize) -> Vec<f32> {
        (0..len).map(|_| rng.gaussian() as f32).collect()
    }

    /// `dst (+)= lhs · rhs` by the definition, in f64.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        dst: &mut [f32],
        (drs, dcs): (usize, usize),
        lhs: &Matrix,
        rhs: &Matrix,
        (m, n, k): (usize, usize, usize),
        accumulate: bool,
    ) {
        for r in 0..m {
            for c in 0..n {
                let sum: f64 = (0..k)
                    .map(|i| {
                        f64::from(lhs.data[r * lhs.row_stride + i * lhs.col_stride])
                            * f64::from(rhs.data[i * rhs.row_stride + c * rhs.col_stride])
                    })
                    .sum();
                let cell = &mut dst[r * drs + c * dcs];
                *cell = if accumulate { (f64::from(*cell) + sum) as f32 } else { sum as f32 };
            }
        }
    }

    #[test]
    fn strided_products_match_the_definition_with_and_without_accumulation() {
        let mut rng = Rng::new(7);
        for (m, n, k) in [(1, 1, 1), (5, 3, 7), (37, 19, 24), (64, 65, 33), (3, 4, 0)] {
            // Row-major operands, then both transposed through their strides.
            for transposed in [false, true] {
                let (a, b) = (random(&mut rng, m * k), random(&mut rng, k * n));
                let (lhs, rhs) = if transposed {
                    (
                        Matrix { data: &a, row_stride: 1, col_stride: m },
                        Matrix { data: &b, row_stride: 1, col_stride: k },
                    )
                } else {
                    (
                        Matrix { data: &a, row_stride: k, col_stride: 1 },
                        Matrix { data: &b, row_stride: n, col_stride: 1 },
                    )
                };
                for accumulate in [false, true] {
                    for parallelism in [Parallelism::None, Parallelism::Rayon(2)] {
                        let start = random(&mut rng, m * n);
                        let mut want = start.clone();
                        reference(&mut want, (n, 1), &lhs, &rhs, (m, n, k), accumulate);
                        let mut got = start.clone();
                        let dst = MatrixMut { data: &mut got, row_stride: n, col_stride: 1 };
                        matmul(dst, lhs, rhs, (m, n, k), accumulate, parallelism);
                        for (g, w) in got.iter().zip(&want) {
                            assert!(
                                (g - w).abs() < 1e-4 * w.abs().max(1.0),
                                "{m}x{n}x{k} t{transposed} a{accumulate}: {g} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    #[should_panic(expected = "matmul rhs out of bounds")]
    fn a_view_past_its_slice_is_refused() {
        let (a, b, mut out) = (vec![1.0; 6], vec![1.0; 5], vec![0.0; 4]);
        let dst = MatrixMut { data: &mut out, row_stride: 2, col_stride: 1 };
        let lhs = Matrix { data: &a, row_stride: 3, col_stride: 1 };
        let rhs = Matrix { data: &b, row_stride: 2, col_stride: 1 };
        matmul(dst, lhs, rhs, (2, 2, 3), false, Parallelism::None);
    }
}
