//! CPU kernels for the MobileNet-style CNNs, which candle runs slowly: its grouped convolution
//! runs one conv per group (about 30x slower than torch for depthwise), its 1x1 convolution copies
//! element by element, and its 3x3 convolution reaches a fifth of torch's speed.
//!
//! The CNNs here only need three kinds of layer, each followed by a BatchNorm and usually ReLU6:
//! the BatchNorm is folded into the weights at load time ([`ConvBnAct`]), and the bias and
//! activation are fused into the kernels. The layers then run as one [`InvertedResidualNet`]:
//! channels-last, image by image, each inverted residual block fused over bands of rows.

use candle_core::{CpuStorage, Layout, Result, Tensor, bail};
use candle_nn::VarBuilder;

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
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use candle_core::{DType, Device};

    use super::depthwise::{Depthwise, Rows};
    use super::pointwise::Pointwise;
    use super::scratch::Scratch;
    use super::unrolled::UnrolledConv;
    use super::*;
    use crate::kernels::dispatch::{Isa, with_isa};
    use crate::rng::Rng;

    thread_local! {
        /// Seeded per test thread, so each test draws the same values every run.
        static RNG: std::cell::RefCell<Rng> = std::cell::RefCell::new(Rng::new(5));
    }

    fn random(shape: &[usize]) -> Tensor {
        let values: Vec<f32> =
            RNG.with(|rng| (0..shape.iter().product()).map(|_| rng.borrow_mut().gaussian() as f32).collect());
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    /// A layer with random weights, scaled so activations stay near 1 through a deep stack.
    fn layer(spec: ConvSpec, activation: Activation) -> ConvBnAct {
        let per_group_in = if spec.depthwise { 1 } else { spec.in_channels };
        let fan_in = (per_group_in * spec.kernel * spec.kernel) as f64;
        let weight = (random(&[spec.out_channels, per_group_in, spec.kernel, spec.kernel]) / fan_in.sqrt()).unwrap();
        let bias = (random(&[spec.out_channels]) * 0.1).unwrap();
        ConvBnAct { weight, bias, spec, activation }
    }

    /// candle's own conv2d (symmetric padding only, so the input is padded first), bias, activation.
    fn reference(layer: &ConvBnAct, x: &Tensor) -> Tensor {
        let (_, channels, height, width) = x.dims4().unwrap();
        let ConvSpec { kernel, stride, depthwise, .. } = layer.spec;
        let pad = layer.spec.padding.resolve(height, width, kernel, stride);
        let padded = x.pad_with_zeros(2, pad.top, pad.bottom).unwrap().pad_with_zeros(3, pad.left, pad.right).unwrap();
        let groups = if depthwise { channels } else { 1 };
        let out = padded.conv2d(&layer.weight, 0, stride, 1, groups).unwrap();
        let out = out.broadcast_add(&layer.bias.reshape((1, (), 1, 1)).unwrap()).unwrap();
        match layer.activation {
            Activation::Relu6 => out.clamp(0f32, 6f32).unwrap(),
            Activation::Identity => out,
        }
    }

    /// One image [C, H, W] of a batch as NHWC values.
    fn nhwc(x: &Tensor) -> Vec<f32> {
        x.permute((1, 2, 0)).unwrap().flatten_all().unwrap().to_vec1().unwrap()
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar().unwrap()
    }

    fn max_abs_diff_values(ours: &[f32], theirs: &[f32]) -> f32 {
        assert_eq!(ours.len(), theirs.len());
        ours.iter().zip(theirs).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max)
    }

    const PADDINGS: [Padding; 4] = [
        Padding { top: 0, bottom: 0, left: 0, right: 0 },
        Padding { top: 1, bottom: 1, left: 1, right: 1 },
        Padding { top: 0, bottom: 1, left: 0, right: 1 },
        Padding { top: 1, bottom: 2, left: 2, right: 1 },
    ];

    #[test]
    fn depthwise_matches_candle_grouped_conv_on_every_instruction_set() {
        for isa in Isa::available() {
            eprintln!("{isa:?}");
            with_isa(isa, depthwise_matches_candle_grouped_conv);
        }
    }

    fn depthwise_matches_candle_grouped_conv() {
        // 83 channels: a block of 64, one of 16 and 3 left over.
        let channels = 83;
        for kernel in [3, 5] {
            for stride in [1, 2] {
                for padding in PADDINGS {
                    for (height, width) in [(12, 12), (13, 10), (10, 11)] {
                        let spec = ConvSpec::depthwise(channels, kernel, stride, PaddingMode::Fixed(padding));
                        let conv = layer(spec, Activation::Relu6);
                        let x = random(&[1, channels, height, width]);
                        let expected = nhwc(&reference(&conv, &x).squeeze(0).unwrap());
                        let (input, dw) = (nhwc(&x.squeeze(0).unwrap()), Depthwise::new(&conv).unwrap());
                        let (out_h, out_w) = dw.output_size(height, width).unwrap();
                        let row = out_w * channels;
                        // All rows from the whole map, then two ranges from only the rows they read.
                        let mut ours = vec![0.0; out_h * row];
                        let whole = Rows { data: &input, first_row: 0, height, width };
                        dw.run(&whole, padding, 0..out_h, &mut ours);
                        let err = max_abs_diff_values(&ours, &expected);
                        assert!(err < 1e-5, "k{kernel} s{stride} {padding:?} {height}x{width}: max error {err}");
                        let (top, bottom) = ours.split_at_mut(out_h / 2 * row);
                        for (rows, out) in [(0..out_h / 2, top), (out_h / 2..out_h, bottom)] {
                            let held = dw.input_rows(&rows, padding, height);
                            let data = &input[held.start * width * channels..held.end * width * channels];
                            let part = Rows { data, first_row: held.start, height, width };
                            out.fill(f32::NAN);
                            dw.run(&part, padding, rows, out);
                        }
                        let err = max_abs_diff_values(&ours, &expected);
                        assert!(err < 1e-5, "k{kernel} s{stride} {padding:?} {height}x{width} in parts: error {err}");
                    }
                }
            }
        }
    }

    #[test]
    fn pointwise_matches_candle_conv_on_every_instruction_set() {
        for isa in Isa::available() {
            eprintln!("{isa:?}");
            with_isa(isa, pointwise_matches_candle_conv);
        }
    }

    fn pointwise_matches_candle_conv() {
        let (channels, out_channels, (height, width)) = (19, 37, (9, 7));
        let x = random(&[1, channels, height, width]);
        for activation in [Activation::Relu6, Activation::Identity] {
            let conv = layer(ConvSpec::pointwise(channels, out_channels), activation);
            let pointwise = Pointwise::new(&conv).unwrap();
            let expected = reference(&conv, &x).squeeze(0).unwrap();
            let input = nhwc(&x.squeeze(0).unwrap());
            let mut ours = vec![0.0; height * width * out_channels];
            pointwise.run(&input, &mut ours, None);
            assert!(max_abs_diff_values(&ours, &nhwc(&expected)) < 1e-5);
            // Channels-first, a range of output channels at a time.
            let mut planes = vec![0.0; out_channels * height * width];
            let (first, rest) = planes.split_at_mut(10 * height * width);
            pointwise.run_channels_first(&input, 0..10, first);
            pointwise.run_channels_first(&input, 10..out_channels, rest);
            let expected_planes: Vec<f32> = expected.flatten_all().unwrap().to_vec1().unwrap();
            assert!(max_abs_diff_values(&planes, &expected_planes) < 1e-5);
        }
        // The residual goes in before the activation.
        let conv = layer(ConvSpec::pointwise(channels, channels), Activation::Relu6);
        let input = nhwc(&x.squeeze(0).unwrap());
        let mut ours = vec![0.0; input.len()];
        Pointwise::new(&conv).unwrap().run(&input, &mut ours, Some(&input));
        let linear = ConvBnAct { activation: Activation::Identity, ..conv };
        let expected = (reference(&linear, &x) + &x).unwrap().clamp(0f32, 6f32).unwrap();
        assert!(max_abs_diff_values(&ours, &nhwc(&expected.squeeze(0).unwrap())) < 1e-5);
    }

    #[test]
    fn unrolled_conv_matches_candle_conv_on_every_instruction_set() {
        for isa in Isa::available() {
            eprintln!("{isa:?}");
            with_isa(isa, unrolled_conv_matches_candle_conv);
        }
    }

    fn unrolled_conv_matches_candle_conv() {
        // 61 x 70 at stride 1 is more than one block of output pixels, split mid-row.
        for (kernel, stride, (height, width)) in [(3, 2, (15, 12)), (3, 1, (61, 70)), (1, 2, (15, 12)), (5, 2, (17, 9))]
        {
            for padding in PADDINGS {
                let conv = layer(ConvSpec::dense(3, 8, kernel, stride, PaddingMode::Fixed(padding)), Activation::Relu6);
                let x = random(&[1, 3, height, width]);
                let expected = nhwc(&reference(&conv, &x).squeeze(0).unwrap());
                let unrolled = UnrolledConv::new(&conv).unwrap();
                let (out_h, out_w) = unrolled.output_size(height, width).unwrap();
                let image: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
                let mut ours = vec![0.0; out_h * out_w * 8];
                let (top, bottom) = ours.split_at_mut(out_h / 3 * out_w * 8);
                unrolled.run(&image, (height, width), 0..out_h / 3, top, &mut Scratch::default());
                unrolled.run(&image, (height, width), out_h / 3..out_h, bottom, &mut Scratch::default());
                let err = max_abs_diff_values(&ours, &expected);
                assert!(err < 1e-5, "k{kernel} s{stride} {padding:?}: max error {err}");
            }
        }
    }

    /// A small network with every kind of block: no expansion, strides 1 and 2, 3x3 and 5x5,
    /// fixed and TF-"SAME" padding, residuals, odd widths, maps tall enough for several bands.
    fn small_network() -> (ConvBnAct, Vec<[Option<ConvBnAct>; 3]>, Vec<bool>, ConvBnAct) {
        let same = PaddingMode::TfSame;
        let pad1 = PaddingMode::Fixed(Padding::uniform(1));
        let stem = layer(ConvSpec::dense(3, 16, 3, 2, same), Activation::Relu6);
        let mut blocks = Vec::new();
        let mut residuals = Vec::new();
        let mut in_channels = 16;
        for (expansion, out_channels, kernel, stride, padding) in
            [(1, 16, 3, 1, pad1), (6, 24, 5, 2, same), (6, 24, 3, 1, pad1), (4, 19, 3, 2, pad1), (6, 19, 5, 1, same)]
        {
            let hidden = in_channels * expansion;
            let expand = (expansion > 1).then(|| layer(ConvSpec::pointwise(in_channels, hidden), Activation::Relu6));
            let depthwise = layer(ConvSpec::depthwise(hidden, kernel, stride, padding), Activation::Relu6);
            let project = layer(ConvSpec::pointwise(hidden, out_channels), Activation::Identity);
            blocks.push([expand, Some(depthwise), Some(project)]);
            residuals.push(stride == 1 && in_channels == out_channels);
            in_channels = out_channels;
        }
        (stem, blocks, residuals, layer(ConvSpec::pointwise(in_channels, 40), Activation::Relu6))
    }

    #[test]
    fn network_matches_candle_layer_by_layer() {
        let (stem, layers, residuals, head) = small_network();
        let blocks = layers.iter().zip(&residuals).map(|([expand, depthwise, project], &residual)| {
            InvertedResidual::new(expand.as_ref(), depthwise.as_ref().unwrap(), project.as_ref().unwrap(), residual)
        });
        let net = InvertedResidualNet::new(&stem, blocks.collect::<Result<_>>().unwrap(), &head).unwrap();
        // Three images: with two threads, two run side by side and the third splits its rows.
        for (height, width) in [(250, 90), (61, 47)] {
            let x = random(&[3, 3, height, width]);
            let mut expected = reference(&stem, &x);
            for ([expand, depthwise, project], &residual) in layers.iter().zip(&residuals) {
                let hidden = expand.as_ref().map_or(expected.clone(), |e| reference(e, &expected));
                let out = reference(project.as_ref().unwrap(), &reference(depthwise.as_ref().unwrap(), &hidden));
                expected = if residual { (out + &expected).unwrap() } else { out };
            }
            let expected = reference(&head, &expected);
            let ours = net.forward(&x).unwrap();
            let err = max_abs_diff(&ours, &expected);
            assert!(err < 1e-4, "{height}x{width}: max error {err}");
        }
    }

    #[test]
    fn blocks_that_do_not_chain_are_errors() {
        let (stem, layers, _, head) = small_network();
        let [_, depthwise, project] = &layers[1];
        let (depthwise, project) = (depthwise.as_ref().unwrap(), project.as_ref().unwrap());
        // Another block's depthwise layer does not fit this expansion; no residual at stride 2.
        let other_depthwise = layers[2][1].as_ref().unwrap();
        assert!(InvertedResidual::new(layers[1][0].as_ref(), other_depthwise, project, false).is_err());
        assert!(InvertedResidual::new(layers[1][0].as_ref(), depthwise, project, true).is_err());
        let block = InvertedResidual::new(layers[1][0].as_ref(), depthwise, project, false).unwrap();
        assert!(InvertedResidualNet::new(&stem, vec![block.clone(), block], &head).is_err());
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
        let err = max_abs_diff(&reference(&layer, &x), &expected.unwrap());
        assert!(err < 1e-4, "max error {err}");
    }

    #[test]
    fn bad_inputs_are_errors_and_an_empty_batch_is_empty() {
        let (stem, layers, residuals, head) = small_network();
        let blocks = layers.iter().zip(&residuals).map(|([expand, depthwise, project], &residual)| {
            InvertedResidual::new(expand.as_ref(), depthwise.as_ref().unwrap(), project.as_ref().unwrap(), residual)
        });
        let net = InvertedResidualNet::new(&stem, blocks.collect::<Result<_>>().unwrap(), &head).unwrap();
        let empty = net.forward(&Tensor::zeros((0, 3, 64, 64), DType::F32, &Device::Cpu).unwrap()).unwrap();
        assert_eq!(empty.dims(), [0, 40, 8, 8]);
        assert!(net.forward(&random(&[1, 4, 64, 64])).is_err(), "four input channels");
        assert!(net.forward(&random(&[1, 3, 64, 64]).to_dtype(DType::F16).unwrap()).is_err(), "f16 input");
        let too_big = layer(ConvSpec::depthwise(4, 5, 1, PaddingMode::Fixed(Padding::default())), Activation::Relu6);
        assert!(Depthwise::new(&too_big).unwrap().output_size(2, 2).is_err(), "a 2x2 map under a 5x5 kernel");
        let dense = layer(ConvSpec::dense(4, 4, 3, 1, PaddingMode::TfSame), Activation::Relu6);
        assert!(Pointwise::new(&dense).is_err() && Depthwise::new(&dense).is_err());
    }
}
