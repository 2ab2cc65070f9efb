//! CPU kernels candle lacks or runs slowly: depthwise convolution, convolution as matmul.
//!
//! candle's grouped convolution runs one conv per group (about 30x slower than torch for
//! depthwise), its 1x1 convolution copies element by element, and its 3x3 convolution reaches a
//! fifth of torch's speed. The CNNs here only need three kinds of layer, each followed by a
//! BatchNorm and usually ReLU6: the BatchNorm is folded into the weights at load time, and the
//! bias and activation are fused into the kernels so no extra pass over the output is needed.

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor, bail};
use candle_nn::VarBuilder;
use rayon::prelude::*;

mod depthwise;
mod inverted_residual;
mod network;
mod pointwise;
mod scratch;
mod unrolled;

pub use inverted_residual::InvertedResidual;
pub use network::InvertedResidualNet;

/// The nonlinearity fused into a convolution's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Identity,
    /// min(max(x, 0), 6), the activation of MobileNetV2 and EfficientNet-Lite.
    Relu6,
}

impl Activation {
    #[inline(always)]
    fn apply(self, values: &mut [f32]) {
        if self == Self::Relu6 {
            values.iter_mut().for_each(|v| *v = v.clamp(0.0, 6.0));
        }
    }
}

/// Zero padding on each side of a feature map, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Padding {
    pub top: usize,
    pub bottom: usize,
    pub left: usize,
    pub right: usize,
}

impl Padding {
    pub fn uniform(pixels: usize) -> Self {
        Self { top: pixels, bottom: pixels, left: pixels, right: pixels }
    }

    /// TensorFlow's "SAME" padding: the output is ceil(input / stride), and when the total padding
    /// is odd the extra pixel goes to the bottom and right (torch would put it on both sides).
    pub fn tf_same(height: usize, width: usize, kernel: usize, stride: usize) -> Self {
        let split = |size: usize| {
            let total = ((size.div_ceil(stride) - 1) * stride + kernel).saturating_sub(size);
            (total / 2, total - total / 2)
        };
        let (top, bottom) = split(height);
        let (left, right) = split(width);
        Self { top, bottom, left, right }
    }

    fn output_size(&self, height: usize, width: usize, kernel: usize, stride: usize) -> Result<(usize, usize)> {
        let padded = (height + self.top + self.bottom, width + self.left + self.right);
        if height == 0 || width == 0 || padded.0 < kernel || padded.1 < kernel || stride == 0 {
            bail!("a {height}x{width} input padded by {self:?} is too small for a {kernel}x{kernel}/{stride} kernel");
        }
        Ok(((padded.0 - kernel) / stride + 1, (padded.1 - kernel) / stride + 1))
    }
}

/// How a layer pads its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PaddingMode {
    Fixed(Padding),
    /// TensorFlow "SAME", computed from each input's size.
    TfSame,
}

impl PaddingMode {
    fn resolve(self, height: usize, width: usize, kernel: usize, stride: usize) -> Padding {
        match self {
            Self::Fixed(padding) => padding,
            Self::TfSame => Padding::tf_same(height, width, kernel, stride),
        }
    }
}

/// Checks that a custom op's argument is contiguous f32 and returns its elements.
fn f32_slice<'a>(storage: &'a CpuStorage, layout: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = storage else { bail!("{what} must be f32") };
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("{what} must be contiguous"),
    }
}

/// Depthwise convolution with bias and activation: x [B,C,H,W], weight [C,1,k,k], bias [C].
struct DepthwiseConv2d {
    stride: usize,
    padding: Padding,
    activation: Activation,
}

impl CustomOp3 for DepthwiseConv2d {
    fn name(&self) -> &'static str {
        "depthwise-conv2d"
    }

    fn cpu_fwd(
        &self,
        x_storage: &CpuStorage,
        x_layout: &Layout,
        w_storage: &CpuStorage,
        w_layout: &Layout,
        b_storage: &CpuStorage,
        b_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (batch, channels, height, width) = x_layout.shape().dims4()?;
        let (w_channels, one, kernel, kernel_w) = w_layout.shape().dims4()?;
        if w_channels != channels || one != 1 || kernel != kernel_w || b_layout.shape().dims1()? != channels {
            bail!("depthwise weight {:?} / bias {:?} do not fit {channels} channels", w_layout.dims(), b_layout.dims());
        }
        let x = f32_slice(x_storage, x_layout, "depthwise input")?;
        let weights = f32_slice(w_storage, w_layout, "depthwise weight")?;
        let bias = f32_slice(b_storage, b_layout, "depthwise bias")?;
        let (stride, pad) = (self.stride, self.padding);
        let (out_h, out_w) = pad.output_size(height, width, kernel, stride)?;
        if stride > 2 {
            bail!("depthwise convolution supports strides 1 and 2, got {stride}");
        }

        // Each plane is copied, zero-padded, into stride x stride phase planes: padded pixel (r, c)
        // goes to phase (r % s, c % s) at (r / s, c / s). Tap (ky, kx) of output (y, x) then reads
        // (y + ky / s, x + kx / s) of phase (ky % s, kx % s), so over a phase's flat row-major
        // layout every tap is one contiguous run covering all output rows. The outputs are
        // computed over the full phase width and the extra columns dropped when copying out.
        let phase_rows = (height + pad.top + pad.bottom).div_ceil(stride);
        let phase_cols = (width + pad.left + pad.right).div_ceil(stride);
        // One spare row: the dropped columns of the last output row read a little past the phase.
        let phase_len = (phase_rows + 1) * phase_cols;
        let phases_len = stride * stride * phase_len;
        let wide_len = out_h * phase_cols;
        let offsets: Vec<usize> = (0..kernel * kernel)
            .map(|tap| {
                let (ky, kx) = (tap / kernel, tap % kernel);
                let phase = (ky % stride) * stride + kx % stride;
                phase * phase_len + (ky / stride) * phase_cols + kx / stride
            })
            .collect();

        let len = batch * channels * out_h * out_w;
        let mut out = Vec::with_capacity(len);
        out.spare_capacity_mut()[..len].par_chunks_mut(out_h * out_w).enumerate().for_each_init(
            // Every plane writes the same interior, so the zero border survives buffer reuse.
            || vec![0f32; phases_len + wide_len],
            |scratch, (plane, out)| {
                let (phases, wide) = scratch.split_at_mut(phases_len);
                let input = &x[plane * height * width..(plane + 1) * height * width];
                for (y, row) in input.chunks_exact(width).enumerate() {
                    let r = y + pad.top;
                    let phase_row =
                        |phase_col: usize| ((r % stride) * stride + phase_col) * phase_len + (r / stride) * phase_cols;
                    if stride == 1 {
                        let start = phase_row(0) + pad.left;
                        phases[start..start + width].copy_from_slice(row);
                    } else {
                        let (even, odd) = phases.split_at_mut(phase_row(1));
                        let even = &mut even[phase_row(0)..phase_row(0) + phase_cols];
                        deinterleave(row, pad.left, even, &mut odd[..phase_cols]);
                    }
                }
                let channel = plane % channels;
                let taps = &weights[channel * offsets.len()..(channel + 1) * offsets.len()];
                accumulate_taps(wide, phases, &offsets, taps, bias[channel], self.activation);
                for (out_row, wide_row) in out.chunks_exact_mut(out_w).zip(wide.chunks_exact(phase_cols)) {
                    for (o, &v) in out_row.iter_mut().zip(wide_row) {
                        o.write(v);
                    }
                }
            },
        );
        // SAFETY: the loop above wrote every plane of the first `len` elements.
        unsafe { out.set_len(len) };
        Ok((CpuStorage::F32(out), Shape::from((batch, channels, out_h, out_w))))
    }
}

/// Splits an input row, shifted right by `left` columns of padding, into its even and odd padded
/// columns (the two column phases of a stride-2 convolution).
fn deinterleave(row: &[f32], left: usize, even: &mut [f32], odd: &mut [f32]) {
    // With odd padding, input column 0 is an odd padded column and the pairs start one later.
    let lead = left % 2;
    if lead == 1 && !row.is_empty() {
        odd[left / 2] = row[0];
    }
    let base = left.div_ceil(2);
    let pairs = row[lead.min(row.len())..].chunks_exact(2);
    if let [last] = pairs.remainder() {
        even[base + pairs.len()] = *last;
    }
    for ((pair, e), o) in pairs.zip(&mut even[base..]).zip(&mut odd[base..]) {
        *e = pair[0];
        *o = pair[1];
    }
}

/// `out[i] = activation(bias + sum over taps t of weights[t] * src[offsets[t] + i])`, on the
/// widest vectors the CPU has: the crate is built for baseline x86-64 (SSE2), so without the
/// runtime dispatch this inner loop would run 4 lanes wide instead of 16.
fn accumulate_taps(
    out: &mut [f32],
    src: &[f32],
    offsets: &[usize],
    weights: &[f32],
    bias: f32,
    activation: Activation,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F.
            return unsafe { accumulate_taps_avx512(out, src, offsets, weights, bias, activation) };
        }
        if is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2.
            return unsafe { accumulate_taps_avx2(out, src, offsets, weights, bias, activation) };
        }
    }
    accumulate_taps_portable(out, src, offsets, weights, bias, activation)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn accumulate_taps_avx512(
    out: &mut [f32],
    src: &[f32],
    offsets: &[usize],
    weights: &[f32],
    bias: f32,
    act: Activation,
) {
    accumulate_taps_portable(out, src, offsets, weights, bias, act)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn accumulate_taps_avx2(out: &mut [f32], src: &[f32], offsets: &[usize], weights: &[f32], bias: f32, act: Activation) {
    accumulate_taps_portable(out, src, offsets, weights, bias, act)
}

/// Works through the output in tiles small enough to stay in L1 across all the taps; LLVM
/// vectorises the per-tap loop (it does not vectorise a register-blocked form of it).
#[inline(always)]
fn accumulate_taps_portable(
    out: &mut [f32],
    src: &[f32],
    offsets: &[usize],
    weights: &[f32],
    bias: f32,
    activation: Activation,
) {
    const TILE: usize = 256;
    for (tile, chunk) in out.chunks_mut(TILE).enumerate() {
        let start = tile * TILE;
        chunk.fill(bias);
        for (&offset, &w) in offsets.iter().zip(weights) {
            let run = &src[offset + start..offset + start + chunk.len()];
            chunk.iter_mut().zip(run).for_each(|(a, &v)| *a += w * v);
        }
        activation.apply(chunk);
    }
}

/// Dense convolution with bias and activation as matmuls: x [B,C,H,W], weight [O,C,k,k],
/// bias [O]. For a 1x1, stride-1, unpadded conv an image's [C, H*W] already is the right-hand
/// side; otherwise each block of output pixels unrolls its input patches first (im2col).
struct Conv2dMatmul {
    stride: usize,
    padding: Padding,
    activation: Activation,
}

/// Output elements per block: the block one gemm call writes stays in L2 for the bias and
/// activation pass, instead of a separate pass over the whole output from memory.
const BLOCK_ELEMENTS: usize = 1 << 16;

/// The output buffer, shared by the tasks that each write their own disjoint block of it.
struct OutPtr(*mut f32);

// SAFETY: each task writes a disjoint block of the allocation, which outlives the parallel loop.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// A method, so closures capture the `Sync` wrapper rather than the raw pointer field.
    fn at(&self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

impl CustomOp3 for Conv2dMatmul {
    fn name(&self) -> &'static str {
        "conv2d-matmul"
    }

    fn cpu_fwd(
        &self,
        x_storage: &CpuStorage,
        x_layout: &Layout,
        w_storage: &CpuStorage,
        w_layout: &Layout,
        b_storage: &CpuStorage,
        b_layout: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (batch, channels, height, width) = x_layout.shape().dims4()?;
        let (out_channels, w_channels, kernel, kernel_w) = w_layout.shape().dims4()?;
        if w_channels != channels || kernel != kernel_w || b_layout.shape().dims1()? != out_channels {
            bail!("conv weight {:?} / bias {:?} do not fit {channels} channels", w_layout.dims(), b_layout.dims());
        }
        let x = f32_slice(x_storage, x_layout, "conv input")?;
        let weights = f32_slice(w_storage, w_layout, "conv weight")?;
        let bias = f32_slice(b_storage, b_layout, "conv bias")?;
        let (out_h, out_w) = self.padding.output_size(height, width, kernel, self.stride)?;
        let pixels = out_h * out_w;
        let depth = channels * kernel * kernel;
        let unrolled = kernel != 1 || self.stride != 1 || self.padding != Padding::default();
        let shape = Shape::from((batch, out_channels, out_h, out_w));
        let len = shape.elem_count();
        if len == 0 {
            return Ok((CpuStorage::F32(Vec::new()), shape));
        }

        // Tasks are blocks of (image, output channels, output pixels). Pixel blocks keep each
        // block in cache; channel blocks only split small maps further, to feed every thread.
        let col_block = (BLOCK_ELEMENTS / out_channels).next_multiple_of(16).max(64).min(pixels);
        let col_blocks = pixels.div_ceil(col_block);
        let wanted_tasks = 2 * rayon::current_num_threads();
        let row_blocks = wanted_tasks.div_ceil(batch * col_blocks).clamp(1, out_channels.div_ceil(16));
        let row_block = out_channels.div_ceil(row_blocks);
        let row_blocks = out_channels.div_ceil(row_block);

        let mut out = Vec::<f32>::with_capacity(len);
        let out_ptr = OutPtr(out.as_mut_ptr());
        (0..batch * row_blocks * col_blocks).into_par_iter().for_each_init(Vec::new, |columns, task| {
            let (image, row_task, col_task) =
                (task / (row_blocks * col_blocks), task / col_blocks % row_blocks, task % col_blocks);
            let rows = row_task * row_block..((row_task + 1) * row_block).min(out_channels);
            let cols = col_task * col_block..((col_task + 1) * col_block).min(pixels);
            let image_x = &x[image * channels * height * width..(image + 1) * channels * height * width];
            let (rhs, rhs_rs) = if unrolled {
                columns.resize(depth * cols.len(), 0.0);
                self.im2col(image_x, (height, width), kernel, out_w, cols.clone(), columns);
                (columns.as_ptr(), cols.len())
            } else {
                (image_x[cols.start..].as_ptr(), pixels)
            };
            let dst = out_ptr.at((image * out_channels + rows.start) * pixels + cols.start);
            // SAFETY: dst addresses rows x cols of this image's [O, pixels] output, a block no
            // other task touches, inside the allocation; alpha 0 with read_dst false only writes
            // it. weights is [O, depth] and rhs [depth, cols] with row stride rhs_rs, both in bounds.
            unsafe {
                gemm::gemm(
                    rows.len(),
                    cols.len(),
                    depth,
                    dst,
                    1,
                    pixels as isize,
                    false,
                    weights[rows.start * depth..].as_ptr(),
                    1,
                    depth as isize,
                    rhs,
                    1,
                    rhs_rs as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                )
            }
            for (i, &b) in bias[rows.clone()].iter().enumerate() {
                // SAFETY: gemm has just written this row segment of the task's own block.
                let values = unsafe { std::slice::from_raw_parts_mut(dst.wrapping_add(i * pixels), cols.len()) };
                values.iter_mut().for_each(|v| *v += b);
                self.activation.apply(values);
            }
        });
        // SAFETY: the blocks of all tasks tile the whole [B, O, pixels] output, now written.
        unsafe { out.set_len(len) };
        Ok((CpuStorage::F32(out), shape))
    }
}

impl Conv2dMatmul {
    /// Writes row (c, ky, kx) of `columns` as the input pixels that tap (ky, kx) of channel c sees
    /// at each output pixel of `pixels`, zero where it falls in the padding.
    fn im2col(
        &self,
        image: &[f32],
        (height, width): (usize, usize),
        kernel: usize,
        out_w: usize,
        pixels: std::ops::Range<usize>,
        columns: &mut [f32],
    ) {
        let (stride, pad) = (self.stride, self.padding);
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

/// Depthwise convolution: x [B,C,H,W], weight [C,1,k,k], bias [C] to [B,C,H',W'].
pub fn depthwise_conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: Padding,
    activation: Activation,
) -> Result<Tensor> {
    x.contiguous()?.apply_op3_no_bwd(weight, bias, &DepthwiseConv2d { stride, padding, activation })
}

/// Dense convolution as matmul: x [B,C,H,W], weight [O,C,k,k], bias [O] to [B,O,H',W'].
pub fn conv2d_matmul(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: Padding,
    activation: Activation,
) -> Result<Tensor> {
    x.contiguous()?.apply_op3_no_bwd(weight, bias, &Conv2dMatmul { stride, padding, activation })
}

/// Folds an inference-mode BatchNorm (`weight`, `bias`, `running_mean`, `running_var` under `bn`)
/// into the bias-free convolution before it: returns the scaled weight and the new bias.
pub fn fold_batch_norm(conv_weight: &Tensor, bn: VarBuilder, eps: f64) -> Result<(Tensor, Tensor)> {
    let channels = conv_weight.dim(0)?;
    let gamma = bn.get(channels, "weight")?;
    let beta = bn.get(channels, "bias")?;
    let mean = bn.get(channels, "running_mean")?;
    let var = bn.get(channels, "running_var")?;
    let scale = (gamma / (var + eps)?.sqrt()?)?;
    let mut scale_shape = vec![1; conv_weight.rank()];
    scale_shape[0] = channels;
    let weight = conv_weight.broadcast_mul(&scale.reshape(scale_shape)?)?.contiguous()?;
    let bias = (beta - (mean * scale)?)?;
    Ok((weight, bias))
}

/// The shape of a convolution: dense (any kernel) or depthwise (one filter per channel).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    pub in_channels: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
    pub depthwise: bool,
    pub padding: PaddingMode,
}

impl ConvSpec {
    pub fn dense(in_channels: usize, out_channels: usize, kernel: usize, stride: usize, padding: PaddingMode) -> Self {
        Self { in_channels, out_channels, kernel, stride, depthwise: false, padding }
    }

    /// A 1x1, stride-1 convolution: a matmul over channels.
    pub fn pointwise(in_channels: usize, out_channels: usize) -> Self {
        Self::dense(in_channels, out_channels, 1, 1, PaddingMode::Fixed(Padding::default()))
    }

    pub fn depthwise(channels: usize, kernel: usize, stride: usize, padding: PaddingMode) -> Self {
        Self { in_channels: channels, out_channels: channels, kernel, stride, depthwise: true, padding }
    }
}

/// A bias-free convolution, the BatchNorm after it folded in, and its activation fused: the layer
/// MobileNetV2 and EfficientNet-Lite are built from.
#[derive(Debug, Clone)]
pub struct ConvBnAct {
    weight: Tensor,
    bias: Tensor,
    spec: ConvSpec,
    activation: Activation,
}

impl ConvBnAct {
    /// Loads the conv's `weight` from `conv` and its BatchNorm from `bn`.
    pub fn load(conv: VarBuilder, bn: VarBuilder, spec: ConvSpec, bn_eps: f64, activation: Activation) -> Result<Self> {
        let per_group_in = if spec.depthwise { 1 } else { spec.in_channels };
        let weight = conv.get((spec.out_channels, per_group_in, spec.kernel, spec.kernel), "weight")?;
        let (weight, bias) = fold_batch_norm(&weight, bn, bn_eps)?;
        Ok(Self { weight, bias, spec, activation })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.dtype() != DType::F32 {
            bail!("the CNN kernels take f32 input, got {:?}", x.dtype());
        }
        let (_, _, height, width) = x.dims4()?;
        let ConvSpec { kernel, stride, .. } = self.spec;
        let padding = self.spec.padding.resolve(height, width, kernel, stride);
        if self.spec.depthwise {
            depthwise_conv2d(x, &self.weight, &self.bias, stride, padding, self.activation)
        } else {
            conv2d_matmul(x, &self.weight, &self.bias, stride, padding, self.activation)
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::Device;

    use super::*;

    fn random(shape: &[usize]) -> Tensor {
        Tensor::randn(0f32, 1f32, shape, &Device::Cpu).unwrap()
    }

    /// candle's own conv2d (symmetric padding only, so the input is padded first), bias, ReLU6.
    fn reference(x: &Tensor, weight: &Tensor, bias: &Tensor, stride: usize, pad: Padding, groups: usize) -> Tensor {
        let padded = x.pad_with_zeros(2, pad.top, pad.bottom).unwrap().pad_with_zeros(3, pad.left, pad.right).unwrap();
        let out = padded.conv2d(weight, 0, stride, 1, groups).unwrap();
        out.broadcast_add(&bias.reshape((1, (), 1, 1)).unwrap()).unwrap().clamp(0f32, 6f32).unwrap()
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    const PADDINGS: [Padding; 4] = [
        Padding { top: 0, bottom: 0, left: 0, right: 0 },
        Padding { top: 1, bottom: 1, left: 1, right: 1 },
        Padding { top: 0, bottom: 1, left: 0, right: 1 },
        Padding { top: 1, bottom: 2, left: 2, right: 1 },
    ];

    #[test]
    fn depthwise_matches_candle_grouped_conv() {
        for kernel in [3, 5] {
            for stride in [1, 2] {
                for padding in PADDINGS {
                    for (height, width) in [(12, 12), (13, 10), (10, 11)] {
                        let x = random(&[2, 6, height, width]);
                        let weight = random(&[6, 1, kernel, kernel]);
                        let bias = random(&[6]);
                        let ours = depthwise_conv2d(&x, &weight, &bias, stride, padding, Activation::Relu6).unwrap();
                        let theirs = reference(&x, &weight, &bias, stride, padding, 6);
                        let err = max_abs_diff(&ours, &theirs);
                        assert!(err < 1e-4, "k{kernel} s{stride} {padding:?} {height}x{width}: max error {err}");
                    }
                }
            }
        }
    }

    #[test]
    fn pointwise_matches_candle_conv() {
        let x = random(&[2, 16, 9, 7]);
        let weight = random(&[24, 16, 1, 1]);
        let bias = random(&[24]);
        let ours = conv2d_matmul(&x, &weight, &bias, 1, Padding::default(), Activation::Relu6).unwrap();
        let err = max_abs_diff(&ours, &reference(&x, &weight, &bias, 1, Padding::default(), 1));
        assert!(err < 1e-4, "max error {err}");
        let linear = conv2d_matmul(&x, &weight, &bias, 1, Padding::default(), Activation::Identity).unwrap();
        let expected = x.conv2d(&weight, 0, 1, 1, 1).unwrap().broadcast_add(&bias.reshape((1, 24, 1, 1)).unwrap());
        assert!(max_abs_diff(&linear, &expected.unwrap()) < 1e-4);
    }

    #[test]
    fn unrolled_conv_matches_candle_conv() {
        for (kernel, stride) in [(3, 2), (3, 1), (1, 2)] {
            for padding in PADDINGS {
                let x = random(&[2, 3, 15, 12]);
                let weight = random(&[8, 3, kernel, kernel]);
                let bias = random(&[8]);
                let ours = conv2d_matmul(&x, &weight, &bias, stride, padding, Activation::Relu6).unwrap();
                let err = max_abs_diff(&ours, &reference(&x, &weight, &bias, stride, padding, 1));
                assert!(err < 1e-4, "k{kernel} s{stride} {padding:?}: max error {err}");
            }
        }
    }

    #[test]
    fn maps_larger_than_a_block_match_candle_conv() {
        // 8 output channels make blocks of 8192 pixels: these maps need two, split mid-row.
        for (kernel, stride, channels) in [(3, 1, 3), (1, 1, 4)] {
            let padding = Padding::uniform(kernel / 2);
            let x = random(&[2, channels, 96, 100]);
            let weight = random(&[8, channels, kernel, kernel]);
            let bias = random(&[8]);
            let ours = conv2d_matmul(&x, &weight, &bias, stride, padding, Activation::Relu6).unwrap();
            let err = max_abs_diff(&ours, &reference(&x, &weight, &bias, stride, padding, 1));
            assert!(err < 1e-4, "k{kernel}: max error {err}");
        }
    }

    #[test]
    fn tf_same_padding_puts_the_odd_pixel_last() {
        assert_eq!(Padding::tf_same(224, 224, 3, 2), Padding { top: 0, bottom: 1, left: 0, right: 1 });
        assert_eq!(Padding::tf_same(56, 56, 5, 2), Padding { top: 1, bottom: 2, left: 1, right: 2 });
        assert_eq!(Padding::tf_same(14, 14, 5, 1), Padding::uniform(2));
        assert_eq!(Padding::tf_same(7, 9, 3, 2), Padding { top: 1, bottom: 1, left: 1, right: 1 });
    }

    #[test]
    fn folded_batch_norm_matches_conv_then_batch_norm() {
        let (channels, eps) = (5, 1e-3);
        let conv_weight = random(&[channels, 3, 3, 3]);
        let gamma = random(&[channels]);
        let beta = random(&[channels]);
        let mean = random(&[channels]);
        let var = random(&[channels]).abs().unwrap();
        let tensors = HashMap::from([
            ("conv.weight".to_string(), conv_weight.clone()),
            ("bn.weight".to_string(), gamma.clone()),
            ("bn.bias".to_string(), beta.clone()),
            ("bn.running_mean".to_string(), mean.clone()),
            ("bn.running_var".to_string(), var.clone()),
        ]);
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let spec = ConvSpec::dense(3, channels, 3, 1, PaddingMode::Fixed(Padding::uniform(1)));
        let layer = ConvBnAct::load(vb.pp("conv"), vb.pp("bn"), spec, eps, Activation::Identity).unwrap();

        let x = random(&[2, 3, 8, 8]);
        let per_channel = |t: &Tensor| t.reshape((1, channels, 1, 1)).unwrap();
        let conv = x.conv2d(&conv_weight, 1, 1, 1, 1).unwrap();
        let normalised = conv.broadcast_sub(&per_channel(&mean)).unwrap();
        let normalised = normalised.broadcast_div(&per_channel(&(var + eps).unwrap().sqrt().unwrap())).unwrap();
        let expected = normalised.broadcast_mul(&per_channel(&gamma)).unwrap().broadcast_add(&per_channel(&beta));
        let err = max_abs_diff(&layer.forward(&x).unwrap(), &expected.unwrap());
        assert!(err < 1e-4, "max error {err}");
    }

    #[test]
    fn an_empty_batch_gives_an_empty_output() {
        let x = Tensor::zeros((0, 4, 8, 8), DType::F32, &Device::Cpu).unwrap();
        let (weight, bias) = (random(&[6, 4, 1, 1]), random(&[6]));
        let out = conv2d_matmul(&x, &weight, &bias, 1, Padding::default(), Activation::Relu6).unwrap();
        assert_eq!(out.dims(), [0, 6, 8, 8]);
        let (weight, bias) = (random(&[4, 1, 3, 3]), random(&[4]));
        let out = depthwise_conv2d(&x, &weight, &bias, 2, Padding::uniform(1), Activation::Relu6).unwrap();
        assert_eq!(out.dims(), [0, 4, 4, 4]);
    }

    #[test]
    fn non_f32_and_mismatched_shapes_are_errors() {
        let x = random(&[1, 4, 8, 8]);
        let bias = random(&[4]);
        let wrong_channels = random(&[3, 1, 3, 3]);
        assert!(depthwise_conv2d(&x, &wrong_channels, &bias, 1, Padding::uniform(1), Activation::Relu6).is_err());
        let too_big = random(&[4, 1, 5, 5]);
        let tiny = random(&[1, 4, 2, 2]);
        assert!(depthwise_conv2d(&tiny, &too_big, &bias, 1, Padding::default(), Activation::Relu6).is_err());
        let half = x.to_dtype(DType::F16).unwrap();
        assert!(conv2d_matmul(&half, &random(&[4, 4, 1, 1]), &bias, 1, Padding::default(), Activation::Relu6).is_err());
    }
}
