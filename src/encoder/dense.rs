//! Linear layers on row-major f32 buffers, with gemm doing the bias and the residual add.
//!
//! A candle `Linear` is a matmul, then a broadcast add of the bias, and the residual connection
//! after it another pass: two extra trips over every activation. Here the output starts as the
//! bias (or as the residual plus the bias) and gemm accumulates the product into it.

use candle_core::{Result, Tensor, bail};
use rayon::prelude::*;

use crate::kernels::gemm::{Matrix, MatrixMut, Parallelism, matmul};

/// Rows per parallel task of the element-wise passes: enough to amortise a task.
pub(crate) const ROWS_PER_TASK: usize = 64;

/// A tensor's elements as a flat, row-major f32 vector.
pub(super) fn flat(t: &Tensor) -> Result<Vec<f32>> {
    t.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1()
}

/// `y = x W^T + b` for a torch-style weight W [outputs, inputs].
pub(crate) struct Dense {
    /// W^T, [inputs, outputs] row-major: gemm ran up to 20 % faster on that layout than on W's
    /// own at 6k rows, and no slower at 257.
    weight_t: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
}

impl Dense {
    /// `weight` [outputs, inputs] and `bias` [outputs], any float dtype (kept as f32).
    pub(crate) fn new(weight: &Tensor, bias: &Tensor) -> Result<Self> {
        let (outputs, inputs) = weight.dims2()?;
        if bias.dims1()? != outputs {
            bail!("bias {:?} does not fit weight {:?}", bias.dims(), weight.dims());
        }
        Ok(Self { weight_t: flat(&weight.t()?)?, bias: flat(bias)?, inputs })
    }

    pub(crate) fn inputs(&self) -> usize {
        self.inputs
    }

    pub(crate) fn outputs(&self) -> usize {
        self.bias.len()
    }

    /// `out = x W^T + b` for the rows of `x` [rows, inputs]; `out` is [rows, outputs].
    pub(crate) fn forward(&self, x: &[f32], out: &mut [f32]) {
        self.for_rows(out, |row| row.copy_from_slice(&self.bias));
        self.accumulate(x, out);
    }

    /// `out += x W^T + b`: a residual connection, added in place.
    pub(crate) fn forward_add(&self, x: &[f32], out: &mut [f32]) {
        self.for_rows(out, |row| row.iter_mut().zip(&self.bias).for_each(|(o, &b)| *o += b));
        self.accumulate(x, out);
    }

    /// Runs `f` on every output row, in parallel blocks of rows.
    fn for_rows(&self, out: &mut [f32], f: impl Fn(&mut [f32]) + Sync) {
        let outputs = self.outputs();
        out.par_chunks_mut(ROWS_PER_TASK * outputs).for_each(|rows| rows.chunks_exact_mut(outputs).for_each(&f));
    }

    fn accumulate(&self, x: &[f32], out: &mut [f32]) {
        let (inputs, outputs) = (self.inputs, self.outputs());
        let rows = x.len() / inputs;
        assert!(x.len() == rows * inputs && out.len() == rows * outputs, "Dense: buffer sizes do not match");
        matmul(
            MatrixMut { data: out, row_stride: outputs, col_stride: 1 },
            Matrix { data: x, row_stride: inputs, col_stride: 1 },
            Matrix { data: &self.weight_t, row_stride: outputs, col_stride: 1 },
            (rows, outputs, inputs),
            true,
            Parallelism::Rayon(rayon::current_num_threads()),
        )
    }
}

/// A buffer that parallel tasks write in disjoint parts of, each through its own offset.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut(pub *mut f32);

// SAFETY: users write disjoint elements of an allocation that outlives the parallel loop.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// A method, so closures capture the `Sync` wrapper rather than the raw pointer field.
    pub(crate) fn at(&self, offset: usize) -> *mut f32 {
        self.0.wrapping_add(offset)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Module};

    use super::*;
    use crate::rng::Rng;

    /// A seeded standard-normal tensor, so a failure reproduces.
    fn random(rng: &mut Rng, shape: (usize, usize)) -> Tensor {
        let values: Vec<f32> = (0..shape.0 * shape.1).map(|_| rng.gaussian() as f32).collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn forward_and_residual_match_candle_linear() {
        let mut rng = Rng::new(11);
        let (rows, inputs, outputs) = (37, 24, 19);
        let weight = random(&mut rng, (outputs, inputs));
        let bias = random(&mut rng, (1, outputs)).squeeze(0).unwrap();
        let x = random(&mut rng, (rows, inputs));
        let residual = random(&mut rng, (rows, outputs));
        let expected = candle_nn::Linear::new(weight.clone(), Some(bias.clone())).forward(&x).unwrap();

        let dense = Dense::new(&weight, &bias).unwrap();
        let x = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut out = vec![f32::NAN; rows * outputs];
        dense.forward(&x, &mut out);
        let mut summed = residual.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        dense.forward_add(&x, &mut summed);

        let expected_sum = (&expected + &residual).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let expected = expected.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (got, want) in out.iter().zip(&expected).chain(summed.iter().zip(&expected_sum)) {
            assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        }
    }

    #[test]
    fn mismatched_bias_is_an_error() {
        let weight = Tensor::zeros((4, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
        let bias = Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(Dense::new(&weight, &bias).is_err());
    }
}
