//! 1x1 convolutions on NHWC pixels as single-threaded gemm calls, with the bias, residual and
//! activation added in one vectorised pass while the block just written is still in cache.

use candle_core::{Result, bail};

use super::{Activation, ConvBnAct};

/// A strided matrix over a slice: element (r, c) at `data[r * row_stride + c * col_stride]`.
pub(super) struct Matrix<'a> {
    pub data: &'a [f32],
    pub row_stride: usize,
    pub col_stride: usize,
}

/// The writable counterpart of [`Matrix`].
pub(super) struct MatrixMut<'a> {
    pub data: &'a mut [f32],
    pub row_stride: usize,
    pub col_stride: usize,
}

/// Whether an `rows` x `cols` matrix with these strides lies inside a slice of `len` elements.
fn fits(len: usize, (rows, cols): (usize, usize), row_stride: usize, col_stride: usize) -> bool {
    rows == 0 || cols == 0 || (rows - 1) * row_stride + (cols - 1) * col_stride < len
}

/// `dst = lhs · rhs` for an [m, k] lhs and a [k, n] rhs, on the calling thread only: the callers
/// parallelise over images or row bands, which keeps each thread's working set in its own L2.
pub(super) fn matmul(dst: MatrixMut, lhs: Matrix, rhs: Matrix, (m, n, k): (usize, usize, usize)) {
    assert!(fits(dst.data.len(), (m, n), dst.row_stride, dst.col_stride), "matmul dst out of bounds");
    assert!(fits(lhs.data.len(), (m, k), lhs.row_stride, lhs.col_stride), "matmul lhs out of bounds");
    assert!(fits(rhs.data.len(), (k, n), rhs.row_stride, rhs.col_stride), "matmul rhs out of bounds");
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        return dst.data.fill(0.0);
    }
    // SAFETY: the asserts above keep every element the three matrices address inside their slices;
    // alpha 0 with read_dst false only writes dst.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.data.as_mut_ptr(),
            dst.col_stride as isize,
            dst.row_stride as isize,
            false,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// `values[p][c] = activation(values[p][c] + bias[c] + residual[p][c])` over rows of `bias.len()`
/// values. On baseline x86-64 this pass would run 4 lanes wide; the dispatch makes it 16.
pub(super) fn add_bias(values: &mut [f32], bias: &[f32], residual: Option<&[f32]>, activation: Activation) {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F.
            return unsafe { add_bias_avx512(values, bias, residual, activation) };
        }
        if is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2.
            return unsafe { add_bias_avx2(values, bias, residual, activation) };
        }
    }
    add_bias_portable(values, bias, residual, activation)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn add_bias_avx512(values: &mut [f32], bias: &[f32], residual: Option<&[f32]>, activation: Activation) {
    add_bias_portable(values, bias, residual, activation)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn add_bias_avx2(values: &mut [f32], bias: &[f32], residual: Option<&[f32]>, activation: Activation) {
    add_bias_portable(values, bias, residual, activation)
}

#[inline(always)]
fn add_bias_portable(values: &mut [f32], bias: &[f32], residual: Option<&[f32]>, activation: Activation) {
    match residual {
        Some(residual) => {
            assert_eq!(residual.len(), values.len(), "the residual must match the output");
            for (row, skip) in values.chunks_exact_mut(bias.len()).zip(residual.chunks_exact(bias.len())) {
                row.iter_mut().zip(bias).zip(skip).for_each(|((v, b), s)| *v += b + s);
                activation.apply(row);
            }
        }
        None => {
            for row in values.chunks_exact_mut(bias.len()) {
                row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
                activation.apply(row);
            }
        }
    }
}

/// A 1x1 convolution with its BatchNorm folded in: weights stored [in][out], the layout of the
/// right-hand side of a pixels-by-channels matmul.
#[derive(Debug, Clone)]
pub(super) struct Pointwise {
    weights: Vec<f32>,
    bias: Vec<f32>,
    pub in_channels: usize,
    pub out_channels: usize,
    activation: Activation,
}

impl Pointwise {
    pub fn new(layer: &ConvBnAct) -> Result<Self> {
        let spec = layer.spec;
        if spec.depthwise || spec.kernel != 1 || spec.stride != 1 {
            bail!("a pointwise layer must be a dense 1x1 stride-1 conv, got {spec:?}");
        }
        let (out_channels, in_channels) = (spec.out_channels, spec.in_channels);
        let weight = layer.weight.flatten_all()?.to_vec1::<f32>()?;
        let weights =
            (0..in_channels * out_channels).map(|i| weight[(i % out_channels) * in_channels + i / out_channels]);
        let bias = layer.bias.to_vec1::<f32>()?;
        Ok(Self { weights: weights.collect(), bias, in_channels, out_channels, activation: layer.activation })
    }

    /// NHWC pixels [P, in] to [P, out], plus `residual` [P, out] before the activation.
    pub fn run(&self, x: &[f32], out: &mut [f32], residual: Option<&[f32]>) {
        let pixels = out.len() / self.out_channels;
        let dst = MatrixMut { data: out, row_stride: self.out_channels, col_stride: 1 };
        let lhs = Matrix { data: x, row_stride: self.in_channels, col_stride: 1 };
        let rhs = Matrix { data: &self.weights, row_stride: self.out_channels, col_stride: 1 };
        matmul(dst, lhs, rhs, (pixels, self.out_channels, self.in_channels));
        add_bias(out, &self.bias, residual, self.activation);
    }

    /// NHWC pixels [P, in] to output channels `channels` of a channels-first [out, P] map: the
    /// layout the backbones return, written straight from the matmul instead of transposed after.
    pub fn run_channels_first(&self, x: &[f32], channels: std::ops::Range<usize>, out: &mut [f32]) {
        let pixels = x.len() / self.in_channels;
        let dst = MatrixMut { data: out, row_stride: pixels, col_stride: 1 };
        let lhs = Matrix { data: &self.weights[channels.start..], row_stride: 1, col_stride: self.out_channels };
        let rhs = Matrix { data: x, row_stride: 1, col_stride: self.in_channels };
        matmul(dst, lhs, rhs, (channels.len(), pixels, self.in_channels));
        for (row, &b) in out.chunks_exact_mut(pixels).zip(&self.bias[channels]) {
            row.iter_mut().for_each(|v| *v += b);
            self.activation.apply(row);
        }
    }
}
