//! Observation encoders and decoders (DESIGN 3.1), and the fast CPU conv ops they run on.

pub mod conv;
pub mod pixel;
