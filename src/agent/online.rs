//! Acting in the real environment: the posterior filter q(z_t | h_t, e_t) run online over
//! the incoming frames, one row per env copy. A row that starts an episode restarts from
//! the zero state with a zero previous action, as the sequences of training do.

use candle_core::{Device, Module, Result, Tensor};

use crate::encoder::pixel::preprocess;
use crate::nn::noise::Noise;
use crate::world_model::model::WorldModel;
use crate::world_model::rssm::{sample_all, State};

pub struct OnlineFilter {
    pub state: State,
    prev_action: Tensor,
}

impl OnlineFilter {
    pub fn new(wm: &WorldModel, copies: usize, device: &Device) -> Result<Self> {
        let state = wm.rssm.initial(copies, device)?;
        let prev_action = Tensor::zeros((copies, wm.rssm.action_dim()), candle_core::DType::F32, device)?;
        Ok(OnlineFilter { state, prev_action })
    }

    /// Take in frames (n, H, W, C) uint8; rows where `first` is set begin a new episode.
    /// The posterior is sampled, or its mean taken (`sample` false, for evaluation).
    pub fn observe(
        &mut self,
        wm: &WorldModel,
        frames: &Tensor,
        first: &[bool],
        sample: bool,
        noise: &mut Noise,
    ) -> Result<&State> {
        let device = self.prev_action.device().clone();
        let frames = frames.to_device(&device)?;
        let keep: Vec<f32> = first.iter().map(|&f| if f { 0.0 } else { 1.0 }).collect();
        let keep = Tensor::from_vec(keep, (first.len(), 1), &device)?;
        let reset = |t: &Tensor| t.broadcast_mul(&keep);
        let prev = State {
            h: self.state.h.iter().map(reset).collect::<Result<_>>()?,
            z: self.state.z.iter().map(reset).collect::<Result<_>>()?,
        };
        let action = reset(&self.prev_action)?;
        let embed = wm.encoder.forward(&preprocess(&frames)?)?;
        let (h, _) = wm.rssm.prior(&prev, &action)?;
        let posts = wm.rssm.posterior(&h, &embed)?;
        let z = if sample { sample_all(&posts, noise)? } else { posts.iter().map(|d| d.mean.clone()).collect() };
        self.state = State { h, z }.detach();
        Ok(&self.state)
    }

    /// The filter's state as named tensors (`h.<slot>`, `z.<slot>`, `prev_action`), for checkpoints.
    pub fn tensors(&self) -> std::collections::HashMap<String, Tensor> {
        let mut t: std::collections::HashMap<String, Tensor> = std::collections::HashMap::new();
        for (j, (h, z)) in self.state.h.iter().zip(&self.state.z).enumerate() {
            t.insert(format!("h.{j}"), h.clone());
            t.insert(format!("z.{j}"), z.clone());
        }
        t.insert("prev_action".into(), self.prev_action.clone());
        t
    }

    /// Take the state of [`OnlineFilter::tensors`] back; shapes must match.
    pub fn load(&mut self, t: &std::collections::HashMap<String, Tensor>) -> crate::Result<()> {
        let get = |k: &str, like: &Tensor| -> crate::Result<Tensor> {
            match t.get(k) {
                Some(v) if v.shape() == like.shape() => Ok(v.to_device(like.device())?),
                _ => Err(crate::Error::Msg(format!(
                    "checkpoint: the filter state has no {k} of shape {:?}",
                    like.dims()
                ))),
            }
        };
        let h = self
            .state
            .h
            .iter()
            .enumerate()
            .map(|(j, like)| get(&format!("h.{j}"), like))
            .collect::<crate::Result<_>>()?;
        let z = self
            .state
            .z
            .iter()
            .enumerate()
            .map(|(j, like)| get(&format!("z.{j}"), like))
            .collect::<crate::Result<_>>()?;
        self.prev_action = get("prev_action", &self.prev_action)?;
        self.state = State { h, z };
        Ok(())
    }

    /// The actions just sent to the envs, which lead to the next frames (random ones come
    /// from the host).
    pub fn record_action(&mut self, action: &Tensor) -> Result<()> {
        self.prev_action = action.to_device(self.prev_action.device())?.detach();
        Ok(())
    }
}
