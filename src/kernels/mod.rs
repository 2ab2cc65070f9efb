//! The CPU kernels every layer above shares: one gemm entry point, one run-time instruction-set
//! dispatch, and the row-wise vector kernels. The lowest layer: it imports nothing from panoloc.
//!
//! The crate is built for baseline x86-64 (SSE2), which a portable binary has to assume, so each
//! hot loop is compiled once per instruction set and picked at run time ([`dispatched!`]).

pub(crate) mod dispatch;
pub(crate) mod gemm;
pub(crate) mod half_dot;
pub(crate) mod vector;

pub(crate) use dispatch::dispatched;
