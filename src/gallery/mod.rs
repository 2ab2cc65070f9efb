//! The gallery on disk: window descriptors in immutable memory-mapped segments.

pub mod segment;
