//! Thread settings for candle on small machines.
//!
//! candle runs element-wise ops on tensors of 64K elements or more on a pool of its own
//! whose workers spin at a barrier between ops. On the 2-core machines this targets, shared
//! with the env worker processes, that spinning costs more than the second core gives:
//! `cip bench sac` went from 42 to 32 ms per update (84 to 38 for CIP-SAC) with the pool
//! off, and the world-model update did not slow down. Matrix products and the conv ops
//! keep their rayon threads.

/// Run candle's element-wise ops on the calling thread, unless `CANDLE_NUM_THREADS` is set.
/// Call at start-up, before any tensor op.
pub fn serial_elementwise() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: called first thing in main, before any other thread exists.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}
