//! Thread settings for candle on small machines.
//!
//! - candle runs element-wise ops on tensors of 64K elements or more on a pool of its own
//!   whose workers spin at a barrier between ops. On the 2-core machines this targets,
//!   shared with the env worker processes, the spinning costs more than the second core
//!   gives: `cip bench sac` went from 42 to 32 ms per update (84 to 38 for CIP-SAC, both
//!   measured beside a training run) with that pool off. It is off everywhere.
//! - For the small matrix products of SAC (256 x 256 and the like), waking a second rayon
//!   thread costs more than it saves: on an idle machine one SAC update took 22.7 ms with
//!   two threads and 14.5 ms with one. State mode therefore runs on one thread. Pixel mode
//!   keeps every core: its conv ops and larger products gain from them (one world-model
//!   update at 16x50 took 3553 ms with serial products against 3174 ms with both cores).
//!
//! Setting `CANDLE_NUM_THREADS` or `RAYON_NUM_THREADS` yourself overrides these choices.

/// Call before any other thread exists and before any tensor op. `serial`: run everything
/// on the calling thread (state mode).
pub fn configure(serial: bool) {
    // SAFETY (both set_var calls): no other thread exists yet.
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    if serial && std::env::var_os("RAYON_NUM_THREADS").is_none() {
        unsafe { std::env::set_var("RAYON_NUM_THREADS", "1") };
    }
}

/// The cores this process may use (what a peer benchmark gets).
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
