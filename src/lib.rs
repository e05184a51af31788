//! ifactor-cip: an IFactor-style world model of four latent blocks with Causal Information
//! Prioritization, on candle.
//!
//! The modules form a one-way graph, from the building blocks up (docs/design.md, "Layout"):
//! `error`, `device`, `linalg`, `nan_json`, `keys`, `profile` -> `nn` (layers, parameters, Adam, noise,
//! distributions) -> `env` (the bridge to Python), `encoder` -> `world_model` -> `cip` ->
//! `agent` -> `config` -> `train` (run loops, replay, checkpoints, logs) -> `probe` (analysis
//! of a trained model) and `sweep` (grids of runs, here or on SLURM) -> `report` (a sweep's
//! results with bootstrap intervals).

// Numeric kernels index several arrays with one loop variable; an iterator chain would hide
// the arithmetic.
#![allow(clippy::needless_range_loop)]

pub mod agent;
pub mod alloc;
pub mod cip;
pub mod config;
pub mod device;
pub mod encoder;
pub mod env;
pub mod error;
pub mod keys;
pub mod linalg;
pub mod nan_json;
pub mod nn;
pub mod probe;
pub mod profile;
pub mod report;
pub mod sweep;
pub mod threads;
pub mod train;
pub mod world_model;

pub use error::{Error, Result};
