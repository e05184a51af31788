//! The IFactor world model (DESIGN 3): four latent blocks, their losses, imagination.

pub mod config;
pub mod mi;
pub mod rssm;
