//! The inverted residual block (MobileNetV2, EfficientNet-Lite's MBConv) fused over bands of
//! output rows: expand (1x1), depthwise (k x k), project (1x1), residual add.
//!
//! The expanded map is six times wider than the block's input and output; run layer by layer it
//! goes through memory twice per block. Band by band it stays in L2: each band expands only the
//! input rows the previous band has not (the overlap is moved to the front of the buffer), filters
//! them, and projects the result straight into the block's output.

use std::ops::Range;

use candle_core::{Result, bail};

use super::ConvBnAct;
use super::depthwise::{Depthwise, Rows};
use super::pointwise::Pointwise;
use super::scratch::{Scratch, grown};

/// Expanded values per band (256 KiB): with the band's input, output and weights well inside L2.
const BAND_ELEMENTS: usize = 1 << 16;

#[derive(Debug, Clone)]
pub struct InvertedResidual {
    expand: Option<Pointwise>,
    depthwise: Depthwise,
    project: Pointwise,
    residual: bool,
}

impl InvertedResidual {
    /// The block from its layers; `residual` adds the input to the output (stride 1, equal widths).
    pub fn new(expand: Option<&ConvBnAct>, depthwise: &ConvBnAct, project: &ConvBnAct, residual: bool) -> Result<Self> {
        let expand = expand.map(Pointwise::new).transpose()?;
        let (depthwise, project) = (Depthwise::new(depthwise)?, Pointwise::new(project)?);
        let in_channels = expand.as_ref().map_or(depthwise.channels, |e| e.in_channels);
        let hidden = expand.as_ref().map_or(depthwise.channels, |e| e.out_channels);
        if hidden != depthwise.channels || project.in_channels != depthwise.channels {
            bail!(
                "block widths do not chain: {in_channels} -> {hidden} -> {} -> {}",
                depthwise.channels,
                project.in_channels
            );
        }
        if residual && (depthwise.stride != 1 || in_channels != project.out_channels) {
            bail!("a residual block needs stride 1 and equal widths");
        }
        Ok(Self { expand, depthwise, project, residual })
    }

    pub fn in_channels(&self) -> usize {
        self.expand.as_ref().map_or(self.depthwise.channels, |e| e.in_channels)
    }

    pub fn out_channels(&self) -> usize {
        self.project.out_channels
    }

    pub fn output_size(&self, height: usize, width: usize) -> Result<(usize, usize)> {
        self.depthwise.output_size(height, width)
    }

    /// Output rows `rows` ([rows.len(), W', out] in `out`) of one NHWC [H, W, in] image `x`.
    pub(super) fn run(
        &self,
        x: &[f32],
        (height, width): (usize, usize),
        rows: Range<usize>,
        out: &mut [f32],
        scratch: &mut Scratch,
    ) {
        let dw = &self.depthwise;
        let pad = dw.padding(height, width);
        let out_w = (width + pad.left + pad.right - dw.kernel) / dw.stride + 1;
        let (in_row, hidden_row, out_row) =
            (width * self.in_channels(), width * dw.channels, out_w * self.out_channels());
        let band = (BAND_ELEMENTS / (dw.stride * hidden_row)).max(1);
        let max_rows = (band - 1) * dw.stride + dw.kernel;
        grown(&mut scratch.hidden, max_rows * hidden_row);
        // The input rows whose expansion `scratch.hidden` holds.
        let mut held = 0..0;
        for band_start in rows.clone().step_by(band) {
            let band_rows = band_start..(band_start + band).min(rows.end);
            let needed = dw.input_rows(&band_rows, pad, height);
            let src = match &self.expand {
                Some(expand) => {
                    let hidden = &mut scratch.hidden;
                    let first_new = if held.contains(&needed.start) {
                        hidden.copy_within((needed.start - held.start) * hidden_row..held.len() * hidden_row, 0);
                        held.end.min(needed.end)
                    } else {
                        needed.start
                    };
                    let new = &mut hidden[(first_new - needed.start) * hidden_row..needed.len() * hidden_row];
                    expand.run(&x[first_new * in_row..needed.end * in_row], new, None);
                    held = needed.clone();
                    Rows { data: &hidden[..needed.len() * hidden_row], first_row: needed.start, height, width }
                }
                None => Rows { data: x, first_row: 0, height, width },
            };
            let filtered = grown(&mut scratch.depthwise, band_rows.len() * out_w * dw.channels);
            dw.run(&src, pad, band_rows.clone(), filtered);
            let out_band = &mut out[(band_start - rows.start) * out_row..(band_rows.end - rows.start) * out_row];
            let residual = self.residual.then(|| &x[band_start * out_row..band_rows.end * out_row]);
            self.project.run(filtered, out_band, residual);
        }
    }
}
