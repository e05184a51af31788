//! Keep freed memory in the process.
//!
//! A train step allocates activations and gradients of tens to hundreds of megabytes and
//! frees them a moment later. glibc serves blocks above its mmap threshold (at most 32 MiB)
//! with fresh mappings, so every step page-faults and zeroes all of that memory again: a
//! sixth of an encoder-decoder step, measured with perf. Raising the mmap threshold makes
//! glibc reuse the memory instead, and trimming is off: at batch 50x50 a step frees more
//! than a GiB at the top of the heap, which a trim threshold of 1 GiB gave back to the
//! system and the next step faulted in again (390k page faults a step; the 50x50
//! encoder-decoder step went from 8.1 s to 6.1 s without them). The process keeps its peak,
//! which the next step needs anyway.

/// Call once at start-up, before large allocations. Does nothing off glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before other threads
    // allocate, from the main thread.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, -1);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}
