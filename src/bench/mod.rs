//! `cip bench ...`: side-by-side benchmarks. Each prints a table for people and, as its last
//! line, one JSON object with the figures and their ratios.

pub mod conv;
pub mod encdec;
pub mod env;
pub mod gemm;

use std::time::Instant;

/// Time `steps` calls of `step`, returning calls per second.
pub fn rate(steps: usize, mut step: impl FnMut() -> crate::Result<()>) -> crate::Result<f64> {
    let start = Instant::now();
    for _ in 0..steps {
        step()?;
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}
