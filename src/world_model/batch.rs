//! The world model's input: windows of consecutive frames with the actions and rewards
//! around them (the sequence replay in `train` draws them).

use candle_core::{Device, Result, Tensor};

/// A batch of windows, B sequences of T steps.
#[derive(Debug)]
pub struct Batch {
    /// (B, T, H, W, C) uint8.
    pub obs: Tensor,
    /// (B, T, A): the action that led to each frame (zeros at an episode's first frame).
    pub prev_actions: Tensor,
    /// (B, T): the reward of the transition into each frame.
    pub rewards: Tensor,
    /// (B, T): 0 where the frame is terminal, else 1.
    pub cont: Tensor,
    /// (B, T): 1 at an episode's first frame (no action or reward led there).
    pub first: Tensor,
}

impl Batch {
    /// The batch on `device` (one transfer per tensor; the frames stay uint8).
    pub fn to_device(&self, device: &Device) -> Result<Batch> {
        Ok(Batch {
            obs: self.obs.to_device(device)?,
            prev_actions: self.prev_actions.to_device(device)?,
            rewards: self.rewards.to_device(device)?,
            cont: self.cont.to_device(device)?,
            first: self.first.to_device(device)?,
        })
    }
}
