//! The pixel encoder and decoder, on the conv ops of `nn::conv`.

pub mod pixel;
