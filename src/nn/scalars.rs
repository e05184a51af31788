//! Scalars to log, kept where they were computed until one read takes them all: on a GPU
//! each `to_scalar` waits for the device, so a loss that logs fifteen terms would stall it
//! fifteen times.

use std::collections::BTreeMap;

use candle_core::{DType, Result, Tensor};

/// Named scalar tensors, detached, read to the host together by [`Scalars::read`].
#[derive(Debug, Default)]
pub struct Scalars(Vec<(String, Tensor)>);

impl Scalars {
    pub fn new() -> Self {
        Scalars::default()
    }

    /// Log `value` (a scalar tensor) under `name`.
    pub fn push(&mut self, name: impl Into<String>, value: &Tensor) {
        self.0.push((name.into(), value.detach()));
    }

    /// Every value, in one device-to-host transfer.
    pub fn read(self) -> Result<BTreeMap<String, f32>> {
        if self.0.is_empty() {
            return Ok(BTreeMap::new());
        }
        let values: Vec<Tensor> =
            self.0.iter().map(|(_, v)| v.to_dtype(DType::F32)?.reshape(1)).collect::<Result<_>>()?;
        let read = Tensor::cat(&values, 0)?.to_vec1::<f32>()?;
        Ok(self.0.into_iter().map(|(k, _)| k).zip(read).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_every_value_under_its_name() {
        let d = &candle_core::Device::Cpu;
        let mut s = Scalars::new();
        s.push("b", &Tensor::new(2.5f32, d).unwrap());
        s.push("a", &Tensor::new(&[-1f32], d).unwrap().squeeze(0).unwrap());
        s.push("c", &Tensor::new(7f64, d).unwrap());
        let m = s.read().unwrap();
        assert_eq!(m, BTreeMap::from([("a".into(), -1.0), ("b".into(), 2.5), ("c".into(), 7.0)]));
        assert!(Scalars::new().read().unwrap().is_empty());
    }
}
