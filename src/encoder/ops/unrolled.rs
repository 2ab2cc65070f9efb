//! A dense k x k convolution (the stem) from a channels-first image to NHWC rows: each block of
//! output pixels unrolls its input patches (im2col), then one matmul over the patches.

use std::ops::Range;

use candle_core::{Result, bail};

use super::pointwise::add_bias;
use super::scratch::{Scratch, grown};
use super::{Activation, ConvBnAct, Padding, PaddingMode};
use crate::kernels::gemm::{Matrix, MatrixMut, Parallelism, matmul};

/// Output pixels per block: the unrolled patches (27 values each for an RGB 3x3 stem) stay in L2.
const BLOCK_PIXELS: usize = 2048;

/// A dense convolution with its BatchNorm folded in: weights stored [out][in][k][k].
#[derive(Debug, Clone)]
pub(super) struct UnrolledConv {
    weights: Vec<f32>,
    bias: Vec<f32>,
    pub in_channels: usize,
    pub out_channels: usize,
    kernel: usize,
    stride: usize,
    padding: PaddingMode,
    activation: Activation,
}

impl UnrolledConv {
    pub fn new(layer: &ConvBnAct) -> Result<Self> {
        let spec = layer.spec;
        if spec.depthwise || spec.stride == 0 {
            bail!("an unrolled conv must be dense with a stride, got {spec:?}");
        }
        Ok(Self {
            weights: layer.weight.flatten_all()?.to_vec1::<f32>()?,
            bias: layer.bias.to_vec1::<f32>()?,
            in_channels: spec.in_channels,
            out_channels: spec.out_channels,
            kernel: spec.kernel,
            stride: spec.stride,
            padding: spec.padding,
            activation: layer.activation,
        })
    }

    fn padding(&self, height: usize, width: usize) -> Padding {
        self.padding.resolve(height, width, self.kernel, self.stride)
    }

    pub fn output_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        self.padding(height, width).output_size(height, width, self.kernel, self.stride)
    }

    /// Output rows `rows` of `image` ([C, H, W]) as NHWC [rows.len(), W', out] in `out`.
    pub fn run(
        &self,
        image: &[f32],
        (height, width): (usize, usize),
        rows: Range<usize>,
        out: &mut [f32],
        scratch: &mut Scratch,
    ) {
        let pad = self.padding(height, width);
        let out_w = (width + pad.left + pad.right - self.kernel) / self.stride + 1;
        let depth = self.in_channels * self.kernel * self.kernel;
        let pixels = rows.start * out_w..rows.end * out_w;
        for (block, dst) in out.chunks_mut(BLOCK_PIXELS * self.out_channels).enumerate() {
            let start = pixels.start + block * BLOCK_PIXELS;
            let block_pixels = start..start + dst.len() / self.out_channels;
            let columns = grown(&mut scratch.columns, depth * block_pixels.len());
            self.im2col(image, (height, width), pad, out_w, block_pixels.clone(), columns);
            let n = block_pixels.len();
            let lhs = Matrix { data: columns, row_stride: 1, col_stride: n };
            let rhs = Matrix { data: &self.weights, row_stride: 1, col_stride: depth };
            matmul(
                MatrixMut { data: dst, row_stride: self.out_channels, col_stride: 1 },
                lhs,
                rhs,
                (n, self.out_channels, depth),
                false,
                Parallelism::None,
            );
            add_bias(dst, &self.bias, None, self.activation);
        }
    }

    /// Writes row (c, ky, kx) of `columns` as the input pixels that tap (ky, kx) of channel c sees
    /// at each output pixel of `pixels`, zero where it falls in the padding.
    fn im2col(
        &self,
        image: &[f32],
        (height, width): (usize, usize),
        pad: Padding,
        out_w: usize,
        pixels: Range<usize>,
        columns: &mut [f32],
    ) {
        let (kernel, stride) = (self.kernel, self.stride);
        for (row, column) in columns.chunks_exact_mut(pixels.len()).enumerate() {
            let (channel, ky, kx) = (row / (kernel * kernel), row / kernel % kernel, row % kernel);
            let plane = &image[channel * height * width..(channel + 1) * height * width];
            // One run per output row the block covers.
            let (mut pixel, mut dst) = (pixels.start, &mut column[..]);
            while pixel < pixels.end {
                let (out_y, first_x) = (pixel / out_w, pixel % out_w);
                let (run, rest) = dst.split_at_mut((out_w - first_x).min(pixels.end - pixel));
                let y = (out_y * stride + ky).wrapping_sub(pad.top);
                if y < height {
                    let src = &plane[y * width..(y + 1) * width];
                    for (out_x, value) in (first_x..).zip(run.iter_mut()) {
                        let x = (out_x * stride + kx).wrapping_sub(pad.left);
                        *value = src.get(x).copied().unwrap_or(0.0);
                    }
                } else {
                    run.fill(0.0);
                }
                pixel += run.len();
                dst = rest;
            }
        }
    }
}
