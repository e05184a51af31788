//! The pixel encoder and decoder (the Dreamer / Denoised MDP shapes).
//!
//! Encoder: conv 3 -> d -> 2d -> 4d -> 8d (d = 32), kernel 4, stride 2, ReLU; flattened to
//! 1024 for 64x64 frames. Decoder: linear(feature -> 32d), reshape to (32d, 1, 1), then
//! transposed convs 32d -> 4d (k5) -> 2d (k5) -> d (k6) -> 3 (k6), stride 2, ReLU between.
//! The decoder predicts the mean of a unit-variance Gaussian over pixels.

use crate::keys::documented;
use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Init, Linear, VarBuilder};

use crate::nn::conv::{conv_layer, ConvBackend, ConvSpec};
use crate::nn::Act;

/// Frames (B, H, W, C) uint8 -> network input (B, C, H, W) f32 in [-0.5, 0.5]: x / 255 - 0.5.
pub fn preprocess(frames: &Tensor) -> Result<Tensor> {
    frames.permute((0, 3, 1, 2))?.to_dtype(DType::F32)?.affine(1.0 / 255.0, -0.5)
}

/// A layer's direction: a conv (the encoder's, big to small) or a transposed conv (the
/// decoder's, small to big).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Conv,
    Transposed,
}

/// A conv or transposed-conv layer with bias, on the fast ops of [`crate::nn::conv`].
#[derive(Debug, Clone)]
pub struct ConvLayer {
    weight: Tensor,
    bias: Tensor,
    spec: ConvSpec,
}

impl ConvLayer {
    /// PyTorch's default init: weight and bias uniform in +-1/sqrt(fan_in).
    fn new(vb: VarBuilder, c_in: usize, c_out: usize, k: usize, spec: ConvSpec) -> Result<Self> {
        let transpose = spec.transpose;
        let fan_in = if transpose { c_out * k * k } else { c_in * k * k };
        let bound = 1.0 / (fan_in as f64).sqrt();
        let init = Init::Uniform { lo: -bound, up: bound };
        let shape = if transpose { (c_in, c_out, k, k) } else { (c_out, c_in, k, k) };
        let weight = vb.get_with_hints(shape, "weight", init)?;
        let bias = vb.get_with_hints(c_out, "bias", init)?;
        Ok(ConvLayer { weight, bias, spec })
    }

    /// Stride 2, no padding: the encoder's and decoder's layers.
    fn stride2(
        vb: VarBuilder,
        (c_in, c_out, k): (usize, usize, usize),
        kind: Kind,
        act: Option<Act>,
        backend: ConvBackend,
    ) -> Result<Self> {
        let transpose = kind == Kind::Transposed;
        Self::new(vb, c_in, c_out, k, ConvSpec { stride: 2, pad: 0, transpose, act, backend })
    }
}

impl Module for ConvLayer {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        conv_layer(x, &self.weight, Some(&self.bias), self.spec)
    }
}

documented! {
    #[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(default)]
    pub struct PixelConfig {
        /// Channels of the first conv layer; the others are 2x, 4x, 8x.
        pub depth: usize [AtLeast(1.0)],
        /// Kernel sizes of the encoder's four stride-2 convs.
        pub encoder_kernels: Vec<usize> [Widths],
        /// Kernel sizes of the decoder's four stride-2 transposed convs.
        pub decoder_kernels: Vec<usize> [Widths],
        /// The conv implementation: `fast` (this crate's im2col + GEMM op on a CPU, `gather`
        /// elsewhere), `gather` (index_select / index_add around a matmul, any device) or
        /// `candle` (candle's own ops, far slower; kept for checking).
        pub conv_backend: ConvBackend [Any],
    }
}

impl Default for PixelConfig {
    fn default() -> Self {
        PixelConfig {
            depth: 32,
            encoder_kernels: vec![4, 4, 4, 4],
            decoder_kernels: vec![5, 5, 6, 6],
            conv_backend: ConvBackend::Fast,
        }
    }
}

#[derive(Debug, Clone)]
pub struct PixelEncoder {
    layers: Vec<ConvLayer>,
}

impl PixelEncoder {
    pub fn new(vb: VarBuilder, cfg: &PixelConfig) -> Result<Self> {
        let d = cfg.depth;
        let channels = [3, d, 2 * d, 4 * d, 8 * d];
        let layers = cfg
            .encoder_kernels
            .iter()
            .enumerate()
            .map(|(i, &k)| {
                let shape = (channels[i], channels[i + 1], k);
                ConvLayer::stride2(vb.pp(format!("conv{i}")), shape, Kind::Conv, Some(Act::Relu), cfg.conv_backend)
            })
            .collect::<Result<_>>()?;
        Ok(PixelEncoder { layers })
    }

    /// Size of the embedding of a 64x64 frame.
    pub fn embed_dim(cfg: &PixelConfig) -> usize {
        let side = cfg.encoder_kernels.iter().fold(64, |s, k| (s - k) / 2 + 1);
        8 * cfg.depth * side * side
    }
}

impl Module for PixelEncoder {
    /// (B, 3, 64, 64) preprocessed frames -> (B, embed).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.layers.iter().try_fold(x.clone(), |h, l| l.forward(&h))?;
        h.flatten_from(1)
    }
}

#[derive(Debug, Clone)]
pub struct PixelDecoder {
    fc: Linear,
    layers: Vec<ConvLayer>,
    width: usize,
}

impl PixelDecoder {
    pub fn new(vb: VarBuilder, feature: usize, cfg: &PixelConfig) -> Result<Self> {
        let d = cfg.depth;
        let width = 32 * d;
        let channels = [width, 4 * d, 2 * d, d, 3];
        let fc = candle_nn::linear(feature, width, vb.pp("fc"))?;
        let last = cfg.decoder_kernels.len() - 1;
        let layers = cfg
            .decoder_kernels
            .iter()
            .enumerate()
            .map(|(i, &k)| {
                let (shape, act) = ((channels[i], channels[i + 1], k), (i < last).then_some(Act::Relu));
                ConvLayer::stride2(vb.pp(format!("deconv{i}")), shape, Kind::Transposed, act, cfg.conv_backend)
            })
            .collect::<Result<_>>()?;
        Ok(PixelDecoder { fc, layers, width })
    }
}

impl Module for PixelDecoder {
    /// (B, feature) -> (B, 3, 64, 64) predicted mean of the preprocessed frame.
    fn forward(&self, feature: &Tensor) -> Result<Tensor> {
        let h = self.fc.forward(feature)?.reshape(((), self.width, 1, 1))?;
        self.layers.iter().try_fold(h, |h, l| l.forward(&h))
    }
}

/// Sum of squared errors over pixels, averaged over the batch: -log N(x; mean, 1) up to a constant.
pub fn reconstruction_loss(mean: &Tensor, target: &Tensor) -> Result<Tensor> {
    (mean - target)?.sqr()?.flatten_from(1)?.sum(1)?.mean(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::params::Params;
    use candle_core::Device;

    #[test]
    fn shapes_follow_the_design() {
        let cfg = PixelConfig::default();
        assert_eq!(PixelEncoder::embed_dim(&cfg), 1024);
        let p = Params::new(0);
        let vb = p.builder(&Device::Cpu);
        let enc = PixelEncoder::new(vb.pp("enc"), &cfg).unwrap();
        let dec = PixelDecoder::new(vb.pp("dec"), 1024, &cfg).unwrap();
        let frames = Tensor::zeros((2, 64, 64, 3), DType::U8, &Device::Cpu).unwrap();
        let x = preprocess(&frames).unwrap();
        assert_eq!(x.dims(), &[2, 3, 64, 64]);
        assert!((x.max_all().unwrap().to_scalar::<f32>().unwrap() + 0.5).abs() < 1e-6);
        let e = enc.forward(&x).unwrap();
        assert_eq!(e.dims(), &[2, 1024]);
        assert_eq!(dec.forward(&e).unwrap().dims(), &[2, 3, 64, 64]);
    }
}
