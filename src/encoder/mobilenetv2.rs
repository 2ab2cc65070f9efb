//! ImageNet MobileNetV2 (tonylins/pytorch-mobilenet-v2 layout), up to its 1280-channel feature map.
//!
//! Weights load by the checkpoint's own names (`features.N...`), with every BatchNorm folded into
//! its convolution. The layers run on the kernels in [`super::ops`]; any input size works, the
//! map is the input size / 32 (rounded up).

use candle_core::{Result, Tensor, bail};
use candle_nn::VarBuilder;

use super::ops::{Activation, ConvBnAct, ConvSpec, InvertedResidual, InvertedResidualNet, Padding, PaddingMode};
use super::{Backbone, Features};

/// Channels of the feature map [`MobileNetV2::forward`] returns.
pub const FEATURE_CHANNELS: usize = 1280;

const BN_EPS: f64 = 1e-5;
const STEM_CHANNELS: usize = 32;
/// The inverted residual stages of the paper's table 2: (expansion, output channels, repeats,
/// stride of the first block).
const STAGES: [(usize, usize, usize, usize); 7] =
    [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)];

/// Torch pads 3x3 convolutions by one pixel on every side.
const PAD_3X3: PaddingMode = PaddingMode::Fixed(Padding { top: 1, bottom: 1, left: 1, right: 1 });

/// Expand (1x1) to a wider hidden width, filter depthwise (3x3), project (1x1, linear) back down,
/// and add the input back where stride 1 and equal widths allow it.
fn load_block(
    vb: VarBuilder,
    in_channels: usize,
    out_channels: usize,
    stride: usize,
    expansion: usize,
) -> Result<InvertedResidual> {
    let hidden = in_channels * expansion;
    let conv = vb.pp("conv");
    // The layers sit in an nn.Sequential with a ReLU6 after each BatchNorm but the last: conv
    // and BN at 0/1, 3/4 and 6/7, where an expansion of 1 leaves out the expanding pair.
    let layer =
        |index: usize, spec, activation| ConvBnAct::load(conv.pp(index), conv.pp(index + 1), spec, BN_EPS, activation);
    let (expand, depthwise_index) = if expansion == 1 {
        (None, 0)
    } else {
        (Some(layer(0, ConvSpec::pointwise(in_channels, hidden), Activation::Relu6)?), 3)
    };
    let depthwise = layer(depthwise_index, ConvSpec::depthwise(hidden, 3, stride, PAD_3X3), Activation::Relu6)?;
    let project = layer(depthwise_index + 3, ConvSpec::pointwise(hidden, out_channels), Activation::Identity)?;
    InvertedResidual::new(expand.as_ref(), &depthwise, &project, stride == 1 && in_channels == out_channels)
}

/// MobileNetV2 without its classifier: stem, 17 inverted residual blocks, 1x1 conv to 1280.
pub struct MobileNetV2 {
    net: InvertedResidualNet,
}

impl MobileNetV2 {
    pub fn load(vb: VarBuilder) -> Result<Self> {
        let features = vb.pp("features");
        let stem_spec = ConvSpec::dense(3, STEM_CHANNELS, 3, 2, PAD_3X3);
        let stem = ConvBnAct::load(features.pp("0.0"), features.pp("0.1"), stem_spec, BN_EPS, Activation::Relu6)?;
        let mut blocks = Vec::new();
        let mut in_channels = STEM_CHANNELS;
        for (expansion, out_channels, repeats, first_stride) in STAGES {
            for repeat in 0..repeats {
                let stride = if repeat == 0 { first_stride } else { 1 };
                let block_vb = features.pp(blocks.len() + 1);
                blocks.push(load_block(block_vb, in_channels, out_channels, stride, expansion)?);
                in_channels = out_channels;
            }
        }
        let head_vb = features.pp(blocks.len() + 1);
        let head_spec = ConvSpec::pointwise(in_channels, FEATURE_CHANNELS);
        let head = ConvBnAct::load(head_vb.pp(0), head_vb.pp(1), head_spec, BN_EPS, Activation::Relu6)?;
        Ok(Self { net: InvertedResidualNet::new(&stem, blocks, &head)? })
    }

    /// ImageNet-normalised RGB [B, 3, H, W] to the feature map [B, 1280, H/32, W/32].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (_, channels, _, _) = x.dims4()?;
        if channels != 3 {
            bail!("MobileNetV2 takes RGB input [B, 3, H, W], got {:?}", x.dims());
        }
        self.net.forward(x)
    }
}

impl Backbone for MobileNetV2 {
    fn forward_features(&self, images: &Tensor) -> Result<Features> {
        Ok(Features::Map(self.forward(images)?))
    }
}
