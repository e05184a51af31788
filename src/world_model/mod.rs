//! The IFactor world model (DESIGN 3): four latent blocks, their losses, imagination.

pub mod mi;
