//! EfficientNet-Lite0 (lukemelas layout): feature map and ImageNet head.
//!
//! Lite0 is EfficientNet-B0 made friendly to quantisation: no squeeze-excite, ReLU6 instead of
//! swish, and stem (32) and head (1280) widths fixed. It was trained in TensorFlow, so every conv
//! pads TF-"SAME" style (the odd pixel at the bottom and right) and BatchNorm eps is 1e-3. This is
//! not candle-transformers' EfficientNet, which has squeeze-excite and swish.

use candle_core::{Module, Result, Tensor, bail};
use candle_nn::{Linear, VarBuilder};

use super::ops::{Activation, ConvBnAct, ConvSpec, InvertedResidual, InvertedResidualNet, PaddingMode};
use super::{Backbone, Features};

/// Channels of the feature map [`EfficientNetLite0::forward_features`] returns.
pub const FEATURE_CHANNELS: usize = 1280;
/// ImageNet classes of the head.
pub const CLASSES: usize = 1000;

const BN_EPS: f64 = 1e-3;
const STEM_CHANNELS: usize = 32;
/// B0's block stages, which Lite0 keeps: (kernel, stride of the first block, expansion, output
/// channels, repeats).
const STAGES: [(usize, usize, usize, usize, usize); 7] = [
    (3, 1, 1, 16, 1),
    (3, 2, 6, 24, 2),
    (5, 2, 6, 40, 2),
    (3, 2, 6, 80, 3),
    (5, 1, 6, 112, 3),
    (5, 2, 6, 192, 4),
    (3, 1, 6, 320, 1),
];

/// The mobile inverted bottleneck, here without squeeze-excite: expand (1x1), depthwise (k x k),
/// project (1x1, linear), and the input added back where stride 1 and equal widths allow it
/// (drop-connect is training only).
fn load_block(
    vb: VarBuilder,
    in_channels: usize,
    out_channels: usize,
    kernel: usize,
    stride: usize,
    expansion: usize,
) -> Result<InvertedResidual> {
    let hidden = in_channels * expansion;
    let layer =
        |conv: &str, bn: &str, spec, activation| ConvBnAct::load(vb.pp(conv), vb.pp(bn), spec, BN_EPS, activation);
    let expand = if expansion == 1 {
        None
    } else {
        Some(layer("_expand_conv", "_bn0", ConvSpec::pointwise(in_channels, hidden), Activation::Relu6)?)
    };
    let depthwise_spec = ConvSpec::depthwise(hidden, kernel, stride, PaddingMode::TfSame);
    let depthwise = layer("_depthwise_conv", "_bn1", depthwise_spec, Activation::Relu6)?;
    let project = layer("_project_conv", "_bn2", ConvSpec::pointwise(hidden, out_channels), Activation::Identity)?;
    InvertedResidual::new(expand.as_ref(), &depthwise, &project, stride == 1 && in_channels == out_channels)
}

/// EfficientNet-Lite0: stem, 16 MBConv blocks, 1x1 head conv to 1280, and the ImageNet classifier.
pub struct EfficientNetLite0 {
    net: InvertedResidualNet,
    classifier: Linear,
}

impl EfficientNetLite0 {
    pub fn load(vb: VarBuilder) -> Result<Self> {
        let stem_spec = ConvSpec::dense(3, STEM_CHANNELS, 3, 2, PaddingMode::TfSame);
        let stem = ConvBnAct::load(vb.pp("_conv_stem"), vb.pp("_bn0"), stem_spec, BN_EPS, Activation::Relu6)?;
        let mut blocks = Vec::new();
        let mut in_channels = STEM_CHANNELS;
        for (kernel, first_stride, expansion, out_channels, repeats) in STAGES {
            for repeat in 0..repeats {
                let stride = if repeat == 0 { first_stride } else { 1 };
                let block_vb = vb.pp("_blocks").pp(blocks.len());
                blocks.push(load_block(block_vb, in_channels, out_channels, kernel, stride, expansion)?);
                in_channels = out_channels;
            }
        }
        let head_spec = ConvSpec::pointwise(in_channels, FEATURE_CHANNELS);
        let head = ConvBnAct::load(vb.pp("_conv_head"), vb.pp("_bn1"), head_spec, BN_EPS, Activation::Relu6)?;
        let classifier = candle_nn::linear(FEATURE_CHANNELS, CLASSES, vb.pp("_fc"))?;
        Ok(Self { net: InvertedResidualNet::new(&stem, blocks, &head)?, classifier })
    }

    /// ImageNet-normalised RGB [B, 3, H, W] to the feature map [B, 1280, H/32, W/32].
    pub fn forward_features(&self, x: &Tensor) -> Result<Tensor> {
        let (_, channels, _, _) = x.dims4()?;
        if channels != 3 {
            bail!("EfficientNet-Lite0 takes RGB input [B, 3, H, W], got {:?}", x.dims());
        }
        self.net.forward(x)
    }

    /// ImageNet logits [B, 1000]: the feature map, global average pooled, through the classifier.
    pub fn logits(&self, x: &Tensor) -> Result<Tensor> {
        let pooled = self.forward_features(x)?.mean((2, 3))?;
        self.classifier.forward(&pooled)
    }
}

impl Backbone for EfficientNetLite0 {
    fn forward_features(&self, images: &Tensor) -> Result<Features> {
        Ok(Features::Map(EfficientNetLite0::forward_features(self, images)?))
    }
}
