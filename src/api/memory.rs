//! The server's allocator policy: large blocks go back to the OS when they are freed.
//!
//! glibc serves a block above its mmap threshold with its own mapping and unmaps it on free, but
//! by default it raises that threshold (up to 32 MiB) each time such a block is freed. After the
//! first ingest the encoder's tensors (a 64-window plan: tens of MiB each) therefore come from
//! the heaps of whichever threads ran them, and freed heap memory is only partly returned. A
//! server's RSS then drifts with the mix of requests: in the soak (tests/soak.rs) its peaks climbed
//! from 412 to 509 MB and its troughs to 244 MB, where with the threshold fixed at 1 MiB every
//! peak was 400-405 MB and every trough 139-147 MB. The encoder's speed did not measurably change
//! (docs/RELIABILITY.md). Setting the threshold explicitly turns glibc's adjustment off.

/// Blocks of at least this many bytes get their own mapping.
pub const MMAP_THRESHOLD: usize = 1 << 20;

/// Fixes the mmap threshold at [`MMAP_THRESHOLD`]; call it before the server's threads start.
/// Returns whether the allocator took it (false on a libc that is not glibc).
pub fn return_large_frees_to_the_os() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt sets one allocator parameter under the allocator's own lock.
        unsafe { libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int) == 1 }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    /// Whether glibc gave the block at `ptr` its own mapping: the IS_MMAPPED bit (0x2) of the size
    /// word just before the block, glibc's chunk layout since its first ptmalloc.
    fn is_mmapped(ptr: *const u8) -> bool {
        // SAFETY: `ptr` is the start of a live malloc block; its chunk header precedes it.
        let size_word = unsafe { ptr.cast::<usize>().sub(1).read() };
        size_word & 0x2 != 0
    }

    #[test]
    fn a_large_block_is_mapped_even_after_a_larger_one_was_freed() {
        assert!(return_large_frees_to_the_os());
        // Freeing a mapped 16 MiB block is what raises glibc's threshold when it is not fixed.
        drop(std::hint::black_box(vec![1u8; 16 << 20]));
        let block = std::hint::black_box(vec![1u8; 4 << 20]);
        assert!(is_mmapped(block.as_ptr()), "a 4 MiB block came from the heap");
        let small = std::hint::black_box(vec![1u8; 4 << 10]);
        assert!(!is_mmapped(small.as_ptr()), "a 4 KiB block was mapped");
    }
}
