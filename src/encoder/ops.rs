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

/// The nonlinearity fused into a convolution's output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    Identity,
    /// min(max(x, 0), 6), the activation of MobileNetV2 and EfficientNet-Lite.
    Relu6,
}

impl Activation {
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
        if padded.0 < kernel || padded.1 < kernel || stride == 0 {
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

        // Each thread copies a plane into a zero-padded scratch buffer split into `stride` column
        // phases (column j lands in phase j % stride at j / stride), so every kernel tap reads a
        // contiguous run for every output row and the inner loop vectorises at stride 2 too.
        let padded_rows = height + pad.top + pad.bottom;
        let phase_len = (width + pad.left + pad.right).div_ceil(stride);
        let scratch_len = padded_rows * stride * phase_len;
        let taps = kernel * kernel;

        let mut out = vec![0f32; batch * channels * out_h * out_w];
        out.par_chunks_mut(out_h * out_w).enumerate().for_each_init(
            // Every plane writes the same interior, so the zero border survives buffer reuse.
            || vec![0f32; scratch_len],
            |scratch, (plane, out)| {
                let channel = plane % channels;
                let input = &x[plane * height * width..(plane + 1) * height * width];
                for (y, row) in input.chunks_exact(width).enumerate() {
                    let padded_row = (y + pad.top) * stride;
                    if stride == 1 {
                        let start = padded_row * phase_len + pad.left;
                        scratch[start..start + width].copy_from_slice(row);
                    } else {
                        for (x, &value) in row.iter().enumerate() {
                            let col = x + pad.left;
                            scratch[(padded_row + col % stride) * phase_len + col / stride] = value;
                        }
                    }
                }
                let kernel_weights = &weights[channel * taps..(channel + 1) * taps];
                for (out_y, out_row) in out.chunks_exact_mut(out_w).enumerate() {
                    out_row.fill(bias[channel]);
                    for ky in 0..kernel {
                        let phase_row = (out_y * stride + ky) * stride;
                        for kx in 0..kernel {
                            let tap = kernel_weights[ky * kernel + kx];
                            let start = (phase_row + kx % stride) * phase_len + kx / stride;
                            let src = &scratch[start..start + out_w];
                            out_row.iter_mut().zip(src).for_each(|(o, &v)| *o += tap * v);
                        }
                    }
                    self.activation.apply(out_row);
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((batch, channels, out_h, out_w))))
    }
}

/// Dense convolution with bias and activation as one matmul per image: x [B,C,H,W],
/// weight [O,C,k,k], bias [O]. The input is unrolled (im2col) unless the conv is 1x1, stride 1,
/// unpadded, where [C, H*W] already is the matmul's right-hand side.
struct Conv2dMatmul {
    stride: usize,
    padding: Padding,
    activation: Activation,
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

        let threads = candle_core::utils::get_num_threads();
        let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
        let mut columns = if unrolled { vec![0f32; depth * pixels] } else { Vec::new() };
        let mut out = vec![0f32; batch * out_channels * pixels];
        for (image, dst) in x.chunks_exact(channels * height * width).zip(out.chunks_exact_mut(out_channels * pixels)) {
            let rhs = if unrolled {
                self.im2col(image, (height, width), kernel, (out_h, out_w), &mut columns);
                &columns[..]
            } else {
                image
            };
            // SAFETY: dst is [O, pixels], weights [O, depth] and rhs [depth, pixels], all row-major
            // and as long as these strides say; alpha 0 with read_dst false overwrites dst.
            unsafe {
                gemm::gemm(
                    out_channels,
                    pixels,
                    depth,
                    dst.as_mut_ptr(),
                    1,
                    pixels as isize,
                    false,
                    weights.as_ptr(),
                    1,
                    depth as isize,
                    rhs.as_ptr(),
                    1,
                    pixels as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    parallelism,
                )
            }
        }
        out.par_chunks_mut(pixels).enumerate().for_each(|(row, values)| {
            let b = bias[row % out_channels];
            values.iter_mut().for_each(|v| *v += b);
            self.activation.apply(values);
        });
        Ok((CpuStorage::F32(out), Shape::from((batch, out_channels, out_h, out_w))))
    }
}

impl Conv2dMatmul {
    /// Writes row (c, ky, kx) of `columns` as the input pixels that tap (ky, kx) of channel c sees
    /// for each output pixel, zero where it falls in the padding.
    fn im2col(
        &self,
        image: &[f32],
        (height, width): (usize, usize),
        kernel: usize,
        (out_h, out_w): (usize, usize),
        columns: &mut [f32],
    ) {
        let (stride, pad) = (self.stride, self.padding);
        columns.par_chunks_mut(out_h * out_w).enumerate().for_each(|(row, column)| {
            let (channel, ky, kx) = (row / (kernel * kernel), row / kernel % kernel, row % kernel);
            let plane = &image[channel * height * width..(channel + 1) * height * width];
            for (out_y, dst) in column.chunks_exact_mut(out_w).enumerate() {
                let y = (out_y * stride + ky).wrapping_sub(pad.top);
                if y >= height {
                    dst.fill(0.0);
                    continue;
                }
                for (out_x, value) in dst.iter_mut().enumerate() {
                    let x = (out_x * stride + kx).wrapping_sub(pad.left);
                    *value = if x < width { plane[y * width + x] } else { 0.0 };
                }
            }
        });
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
                    for (height, width) in [(12, 12), (13, 10)] {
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
