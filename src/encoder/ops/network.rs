//! A MobileNet-style network (stem, inverted residual blocks, 1x1 head) run image by image in
//! NHWC, one image per thread: a thread's activations (at most a few MiB) and bands stay in its
//! own L2 across the layers, and no layer waits for the slowest thread. Images left over when the
//! batch does not divide among the threads (a single crop, say) split each layer's rows instead.

use std::ops::Range;

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, bail};
use rayon::prelude::*;

use super::inverted_residual::InvertedResidual;
use super::pointwise::Pointwise;
use super::scratch::{Activations, Pool, Scratch, grown};
use super::unrolled::UnrolledConv;
use super::{ConvBnAct, f32_slice};

pub struct InvertedResidualNet {
    stem: UnrolledConv,
    blocks: Vec<InvertedResidual>,
    head: Pointwise,
    activations: Pool<Activations>,
    scratch: Pool<Scratch>,
}

impl InvertedResidualNet {
    pub fn new(stem: &ConvBnAct, blocks: Vec<InvertedResidual>, head: &ConvBnAct) -> Result<Self> {
        let (stem, head) = (UnrolledConv::new(stem)?, Pointwise::new(head)?);
        let mut channels = stem.out_channels;
        for block in &blocks {
            if block.in_channels() != channels {
                bail!("a block takes {} channels after a layer with {channels}", block.in_channels());
            }
            channels = block.out_channels();
        }
        if head.in_channels != channels {
            bail!("the head takes {} channels after a block with {channels}", head.in_channels);
        }
        Ok(Self { stem, blocks, head, activations: Pool::default(), scratch: Pool::default() })
    }

    /// Channels-first images [B, C, H, W] to the head's feature map [B, out, H', W'].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }

    /// The map size after the stem and after each block.
    fn sizes(&self, height: usize, width: usize) -> Result<Vec<(usize, usize)>> {
        let mut sizes = vec![self.stem.output_size(height, width)?];
        for block in &self.blocks {
            let &(h, w) = sizes.last().expect("the stem's size");
            sizes.push(block.output_size(h, w)?);
        }
        Ok(sizes)
    }

    /// One image [C, H, W] to its head output [out, H', W'], each layer split into `parts` tasks.
    fn forward_image(
        &self,
        image: &[f32],
        input: (usize, usize),
        sizes: &[(usize, usize)],
        out: &mut [f32],
        parts: usize,
    ) {
        self.activations.with(|acts| {
            let widths = std::iter::once(self.stem.out_channels).chain(self.blocks.iter().map(|b| b.out_channels()));
            let largest = sizes.iter().zip(widths).map(|((h, w), c)| h * w * c).max().unwrap_or(0);
            grown(&mut acts.input, largest);
            grown(&mut acts.output, largest);
            let (mut x, mut y) = (&mut acts.input, &mut acts.output);

            let (h, w) = sizes[0];
            let stem_out = &mut x[..h * w * self.stem.out_channels];
            self.split(parts, h, stem_out, |rows, out, scratch| self.stem.run(image, input, rows, out, scratch));
            for (block, pair) in self.blocks.iter().zip(sizes.windows(2)) {
                let ((h, w), (out_h, out_w)) = (pair[0], pair[1]);
                let block_in = &x[..h * w * block.in_channels()];
                let block_out = &mut y[..out_h * out_w * block.out_channels()];
                self.split(parts, out_h, block_out, |rows, out, scratch| {
                    block.run(block_in, (h, w), rows, out, scratch)
                });
                std::mem::swap(&mut x, &mut y);
            }
            let (h, w) = sizes[sizes.len() - 1];
            let features = &x[..h * w * self.head.in_channels];
            self.split(parts, self.head.out_channels, out, |channels, out, _| {
                self.head.run_channels_first(features, channels, out)
            });
        })
    }

    /// Runs `layer` over `units` equal slices of `out` (rows or channels) in up to `parts` tasks.
    fn split(
        &self,
        parts: usize,
        units: usize,
        out: &mut [f32],
        layer: impl Fn(Range<usize>, &mut [f32], &mut Scratch) + Sync,
    ) {
        let unit_len = out.len() / units.max(1);
        let per_part = units.div_ceil(parts.max(1)).max(1);
        if per_part >= units {
            return self.scratch.with(|scratch| layer(0..units, out, scratch));
        }
        out.par_chunks_mut(per_part * unit_len).enumerate().for_each(|(part, chunk)| {
            let start = part * per_part;
            self.scratch.with(|scratch| layer(start..start + chunk.len() / unit_len, chunk, scratch))
        });
    }
}

impl CustomOp1 for InvertedResidualNet {
    fn name(&self) -> &'static str {
        "inverted-residual-net"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (batch, channels, height, width) = layout.shape().dims4()?;
        if channels != self.stem.in_channels {
            bail!("the network takes {} input channels, got {channels}", self.stem.in_channels);
        }
        let x = f32_slice(storage, layout, "network input")?;
        let sizes = self.sizes(height, width)?;
        let (out_h, out_w) = sizes[sizes.len() - 1];
        let (image_len, out_len) = (channels * height * width, self.head.out_channels * out_h * out_w);
        let mut out = vec![0f32; batch * out_len];
        let threads = rayon::current_num_threads();
        let together = batch - batch % threads;
        let (joint, alone) = out.split_at_mut(together * out_len);
        joint
            .par_chunks_mut(out_len)
            .zip(x.par_chunks(image_len))
            .for_each(|(out, image)| self.forward_image(image, (height, width), &sizes, out, 1));
        for (out, image) in alone.chunks_mut(out_len).zip(x[together * image_len..].chunks(image_len)) {
            self.forward_image(image, (height, width), &sizes, out, threads)
        }
        Ok((CpuStorage::F32(out), Shape::from((batch, self.head.out_channels, out_h, out_w))))
    }
}
