//! Working memory kept between forward passes.
//!
//! Buffers of a few MiB that are freed after every pass go back to the OS (glibc maps them
//! separately) and come back as fresh zeroed pages on the next: at batch 8 those page faults were
//! a fifth of MobileNetV2's time. Pools keep them instead, at the cost of holding the largest
//! per-image buffers (a few MiB per concurrent image or band task) for the network's lifetime;
//! they do not grow with the batch.

use std::sync::{Mutex, PoisonError};

/// Per-task scratch for one layer: expanded rows, depthwise output, unrolled patches.
#[derive(Default)]
pub(super) struct Scratch {
    pub hidden: Vec<f32>,
    pub depthwise: Vec<f32>,
    pub columns: Vec<f32>,
}

/// One image's activations between layers: each layer reads one and writes the other.
#[derive(Default)]
pub(super) struct Activations {
    pub input: Vec<f32>,
    pub output: Vec<f32>,
}

/// The first `len` elements of `buffer`, growing it (never shrinking) as needed.
pub(super) fn grown(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    &mut buffer[..len]
}

/// Items handed out to one task at a time; a task that finds none makes a new one.
#[derive(Default)]
pub(super) struct Pool<T>(Mutex<Vec<T>>);

impl<T: Default> Pool<T> {
    pub fn with<R>(&self, f: impl FnOnce(&mut T) -> R) -> R {
        let mut item = self.0.lock().unwrap_or_else(PoisonError::into_inner).pop().unwrap_or_default();
        let result = f(&mut item);
        self.0.lock().unwrap_or_else(PoisonError::into_inner).push(item);
        result
    }
}
