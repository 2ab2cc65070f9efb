//! Depthwise convolution on NHWC rows. With channels innermost every tap of an output pixel is a
//! contiguous run of channels, so the kernel vectorises across channels whatever the map size
//! (down to 7x7), strides need no deinterleaving, and padding is taps left out at the border.

use std::ops::Range;

use candle_core::{Result, bail};

use super::{Activation, ConvBnAct, Padding, PaddingMode};
use crate::kernels::dispatched;

/// The largest kernel side: tap lists live on the stack.
const MAX_KERNEL: usize = 7;

/// Rows `first_row..` of an NHWC [height, width, C] map, held contiguously in `data`.
pub(super) struct Rows<'a> {
    pub data: &'a [f32],
    pub first_row: usize,
    pub height: usize,
    pub width: usize,
}

/// A depthwise k x k convolution with its BatchNorm folded in: weights stored [tap][channel].
#[derive(Debug, Clone)]
pub(super) struct Depthwise {
    weights: Vec<f32>,
    bias: Vec<f32>,
    pub channels: usize,
    pub kernel: usize,
    pub stride: usize,
    padding: PaddingMode,
    activation: Activation,
}

impl Depthwise {
    pub fn new(layer: &ConvBnAct) -> Result<Self> {
        let spec = layer.spec;
        if !spec.depthwise || spec.kernel > MAX_KERNEL || !(1..=2).contains(&spec.stride) {
            bail!("a depthwise layer needs a kernel up to {MAX_KERNEL} and stride 1 or 2, got {spec:?}");
        }
        let (channels, taps) = (spec.out_channels, spec.kernel * spec.kernel);
        let weight = layer.weight.flatten_all()?.to_vec1::<f32>()?;
        let weights = (0..taps * channels).map(|i| weight[(i % channels) * taps + i / channels]).collect();
        let bias = layer.bias.to_vec1::<f32>()?;
        let (kernel, stride, padding, activation) = (spec.kernel, spec.stride, spec.padding, layer.activation);
        Ok(Self { weights, bias, channels, kernel, stride, padding, activation })
    }

    pub fn padding(&self, height: usize, width: usize) -> Padding {
        self.padding.resolve(height, width, self.kernel, self.stride)
    }

    pub fn output_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        self.padding(height, width).output_size(height, width, self.kernel, self.stride)
    }

    /// The input rows that output rows `rows` read.
    pub fn input_rows(&self, rows: &Range<usize>, pad: Padding, height: usize) -> Range<usize> {
        let start = (rows.start * self.stride).saturating_sub(pad.top).min(height);
        let end = ((rows.end - 1) * self.stride + self.kernel).saturating_sub(pad.top).min(height);
        start..end.max(start)
    }

    /// Writes output rows `rows`, [rows.len(), W', C], to `out`; `src` must hold the input rows
    /// they read ([`Self::input_rows`]).
    pub fn run(&self, src: &Rows, pad: Padding, rows: Range<usize>, out: &mut [f32]) {
        depthwise_rows(self, src, pad, rows, out)
    }

    /// The body [`depthwise_rows`] compiles once per instruction set.
    #[inline(always)]
    fn run_portable(&self, src: &Rows, pad: Padding, rows: Range<usize>, out: &mut [f32]) {
        let (k, s, c) = (self.kernel, self.stride, self.channels);
        let out_w = (src.width + pad.left + pad.right - k) / s + 1;
        let row_len = src.width * c;
        // (offset from the window's top-left input, weight offset) of every tap: the list for
        // windows inside the map. Border windows build their own with the outside taps left out.
        let mut full = [(0, 0); MAX_KERNEL * MAX_KERNEL];
        for (tap, entry) in full[..k * k].iter_mut().enumerate() {
            *entry = ((tap / k) * row_len + (tap % k) * c, tap * c);
        }
        let full = &full[..k * k];
        let mut border = [(0, 0); MAX_KERNEL * MAX_KERNEL];
        let valid =
            |start: isize, size: usize| (-start).max(0) as usize..(size as isize - start).clamp(0, k as isize) as usize;
        for (oy, out_row) in rows.zip(out.chunks_exact_mut(out_w * c)) {
            let top = (oy * s) as isize - pad.top as isize;
            let ky = valid(top, src.height);
            for (ox, pixel) in out_row.chunks_exact_mut(c).enumerate() {
                let left = (ox * s) as isize - pad.left as isize;
                let kx = valid(left, src.width);
                if ky.len() == k && kx.len() == k {
                    let base = (top as usize - src.first_row) * row_len + left as usize * c;
                    accumulate(pixel, &src.data[base..], full, &self.weights, &self.bias, self.activation);
                } else {
                    let mut taps = 0;
                    for y in ky.clone() {
                        for x in kx.clone() {
                            let offset = (top + y as isize) as usize - src.first_row;
                            border[taps] = (offset * row_len + (left + x as isize) as usize * c, (y * k + x) * c);
                            taps += 1;
                        }
                    }
                    accumulate(pixel, src.data, &border[..taps], &self.weights, &self.bias, self.activation);
                }
            }
        }
    }
}

dispatched! {
    /// [`Depthwise::run`]: the loops vectorise across channels, 16 lanes wide when dispatched.
    fn depthwise_rows(conv: &Depthwise, src: &Rows, pad: Padding, rows: Range<usize>, out: &mut [f32]) {
        conv.run_portable(src, pad, rows, out)
    }
}

/// One output pixel: `out[c] = activation(bias[c] + sum over taps of weights[w + c] * src[s + c])`.
/// Channels go in blocks of 64 with the sums in registers (four independent chains hide the add
/// latency), then blocks of 16, then one at a time.
#[inline(always)]
fn accumulate(out: &mut [f32], src: &[f32], taps: &[(usize, usize)], weights: &[f32], bias: &[f32], act: Activation) {
    let mut start = 0;
    while start + 64 <= out.len() {
        accumulate_block::<64>(&mut out[start..start + 64], src, taps, weights, bias, start, act);
        start += 64;
    }
    while start + 16 <= out.len() {
        accumulate_block::<16>(&mut out[start..start + 16], src, taps, weights, bias, start, act);
        start += 16;
    }
    for (i, o) in out.iter_mut().enumerate().skip(start) {
        *o = taps.iter().fold(bias[i], |acc, &(s, w)| acc + weights[w + i] * src[s + i]);
        act.apply(std::slice::from_mut(o));
    }
}

#[inline(always)]
fn accumulate_block<const N: usize>(
    out: &mut [f32],
    src: &[f32],
    taps: &[(usize, usize)],
    weights: &[f32],
    bias: &[f32],
    channel: usize,
    act: Activation,
) {
    let mut acc: [f32; N] = bias[channel..channel + N].try_into().expect("a block of N channels");
    for &(s, w) in taps {
        let x: &[f32; N] = src[s + channel..s + channel + N].try_into().expect("a block of N inputs");
        let w: &[f32; N] = weights[w + channel..w + channel + N].try_into().expect("a block of N weights");
        for i in 0..N {
            acc[i] += w[i] * x[i];
        }
    }
    act.apply(&mut acc);
    out.copy_from_slice(&acc);
}
