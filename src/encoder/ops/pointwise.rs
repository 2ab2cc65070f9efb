//! 1x1 convolutions on NHWC pixels as single-threaded gemm calls (the callers parallelise over
//! images or row bands, which keeps each thread's working set in its own L2), with the bias,
//! residual and activation added in one vectorised pass while the block just written is still in
//! cache.

use candle_core::{Result, bail};

use super::{Activation, ConvBnAct};
use crate::kernels::dispatched;
use crate::kernels::gemm::{Matrix, MatrixMut, Parallelism, matmul};

dispatched! {
    /// `values[p][c] = activation(values[p][c] + bias[c] + residual[p][c])` over rows of
    /// `bias.len()` values. On baseline x86-64 this pass would run 4 lanes wide; dispatched, 16.
    pub(super) fn add_bias(values: &mut [f32], bias: &[f32], residual: Option<&[f32]>, activation: Activation) {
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
        matmul(dst, lhs, rhs, (pixels, self.out_channels, self.in_channels), false, Parallelism::None);
        add_bias(out, &self.bias, residual, self.activation);
    }

    /// NHWC pixels [P, in] to output channels `channels` of a channels-first [out, P] map: the
    /// layout the backbones return, written straight from the matmul instead of transposed after.
    pub fn run_channels_first(&self, x: &[f32], channels: std::ops::Range<usize>, out: &mut [f32]) {
        let pixels = x.len() / self.in_channels;
        let dst = MatrixMut { data: out, row_stride: pixels, col_stride: 1 };
        let lhs = Matrix { data: &self.weights[channels.start..], row_stride: 1, col_stride: self.out_channels };
        let rhs = Matrix { data: x, row_stride: 1, col_stride: self.in_channels };
        matmul(dst, lhs, rhs, (channels.len(), pixels, self.in_channels), false, Parallelism::None);
        for (row, &b) in out.chunks_exact_mut(pixels).zip(&self.bias[channels]) {
            row.iter_mut().for_each(|v| *v += b);
            self.activation.apply(row);
        }
    }
}
