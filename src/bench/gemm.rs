//! `cip bench gemm`: the f32 GEMM peak of this machine through the `gemm` crate (by the
//! wrapper every kernel uses), the ceiling that the conv kernels are measured against.

use std::time::Instant;

use gemm::Parallelism;
use ifactor_cip::nn::gemm::{matmul, View};
use serde_json::{json, Value};

/// Best GFLOP/s of an n x n x n f32 GEMM over `reps` runs.
pub fn peak_gflops(n: usize, reps: usize, parallelism: Parallelism) -> f64 {
    let a = vec![1.0f32; n * n];
    let b = vec![0.5f32; n * n];
    let mut c = vec![0f32; n * n];
    let mut best = f64::MAX;
    for _ in 0..reps + 1 {
        let start = Instant::now();
        matmul(&mut c, false, View::row_major(&a, n, n), View::row_major(&b, n, n), parallelism);
        best = best.min(start.elapsed().as_secs_f64());
    }
    2.0 * (n as f64).powi(3) / best * 1e-9
}

pub fn run(n: usize) -> Value {
    let threads = rayon::current_num_threads();
    let one = peak_gflops(n, 5, Parallelism::None);
    let all = peak_gflops(n, 5, Parallelism::Rayon(threads));
    println!("f32 GEMM {n}x{n}x{n}: {one:.1} GFLOP/s on 1 thread, {all:.1} GFLOP/s on {threads} threads");
    json!({"bench": "gemm", "n": n, "threads": threads, "gflops_1_thread": one, "gflops_all_threads": all})
}
