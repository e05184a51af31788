//! Actor-critic in imagination (Dreamer v1, Denoised MDP), with the CIP layer of
//! `agent = "cip"` (CIP Sec. 4, Eq. 4-9).
//!
//! One update:
//! 1. Start states: every posterior state of the batch, detached. For `cip`, a fraction
//!    `cip.aug_ratio` of them takes the `an` and `nn` blocks of another start state
//!    (counterfactual augmentation, Sec. 4.1).
//! 2. Roll out H steps under the priors of all four blocks, actions from the actor.
//!    Rewards and continuation come from the heads on s^r of the next state; for `cip` the
//!    reward is r_t + alpha E_t with E_t = log q(a_t | s_t, s_t+1) - log pi(a_t | s_t),
//!    or H(pi(. | s_t)) - H(q(. | s_t, s_t+1)) (Eq. 5, 8 and 9, `cip.empowerment_estimate`).
//! 3. lambda-returns bootstrap from the slow value target; each step is weighted by the
//!    predicted chance that the episode is still running.
//! 4. The actor maximises the returns: by backpropagation through the dynamics
//!    (tanh-Normal, or straight-through), or by REINFORCE with the value as baseline (the
//!    advantages standardised over the batch). Both add an entropy bonus. The value
//!    regresses on the returns. The rollout reads frozen copies of the world model, the
//!    slow value and q: their weights get no gradient from the actor's step.
//! 5. `cip`: the inverse model q is fitted by maximum likelihood on real posterior
//!    transitions, with the same swap applied to s_t and s_t+1 of a transition
//!    (`cip.inverse_updates` Adam steps).

use std::collections::BTreeMap;

use candle_core::{Device, Module, Tensor};

use super::config::ActorCriticConfig;
use super::policy::{Actor, Sample};
use super::returns::lambda_returns;
use super::value::Value;
use crate::cip::augment::{counterfactual, partners, swap_blocks, SWAPPED};
use crate::cip::config::{CipConfig, EmpowermentEstimate};
use crate::cip::empowerment::{empowered_reward, empowerment, entropy_empowerment, InverseDynamics};
use crate::env::ActionSpace;
use crate::error::Result;
use crate::nn::dist::Target;
use crate::nn::noise::Noise;
use crate::nn::optim::{clipped_step, Adam, AdamConfig};
use crate::nn::params::Params;
use crate::nn::scalars::Scalars;
use crate::nn::Mlp;
use crate::profile::timed;
use crate::world_model::config::{Block, REWARD_RELEVANT};
use crate::world_model::model::{step_actions, WorldModel};
use crate::world_model::rssm::{Rollout, Rssm, State};

/// The pixel agents.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelAgent {
    /// One latent block; the actor and value read it.
    Dreamer,
    /// The actor and value read s^r; no CIP layer.
    Ifactor,
    /// The actor and value read the full state (s^r with `cip.mask_instead`), with the CIP layer.
    Cip,
}

/// The blocks the actor and value read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reads {
    /// Every block (`dreamer`, and `cip`).
    All,
    /// s^r alone (`ifactor`, and `cip` with `cip.mask_instead`).
    RewardRelevant,
}

/// An imagined rollout from a batch of start states.
pub struct Imagined {
    /// s_0 .. s_H.
    pub states: Vec<State>,
    /// The actor's features of s_0 .. s_H.
    pub features: Vec<Tensor>,
    /// a_t ~ pi(. | s_t) for t < H, with log-probabilities and entropies.
    pub samples: Vec<Sample>,
    /// Predicted reward and continuation probability of each step t -> t+1.
    pub rewards: Vec<Tensor>,
    pub cont: Vec<Tensor>,
}

pub struct ActorCritic {
    pub cfg: ActorCriticConfig,
    /// The CIP layer's settings, for `cip` only.
    pub cip: Option<CipConfig>,
    /// Blocks the actor and value read.
    pub reads: Reads,
    pub actor: Actor,
    pub value: Value,
    /// q(a_t | s_t, s_t+1) on ar (`cip` with empowerment only).
    pub inverse: Option<InverseDynamics>,
    pub actor_params: Params,
    pub inverse_params: Params,
    pub actor_opt: Adam,
    pub value_opt: Adam,
    pub inverse_opt: Option<Adam>,
    /// Updates done, for the slow target's schedule.
    pub updates: u64,
}

/// Advantages shifted and scaled to weighted mean 0 and std 1 over the batch: the actor's
/// step then does not depend on the return scale, and a value that has not yet caught up
/// (all advantages positive) does not push every sampled action up.
fn standardise(a: &Tensor, w: &Tensor) -> Result<Tensor> {
    let total = w.sum_all()?;
    let mean = ((a * w)?.sum_all()? / &total)?;
    let centred = a.broadcast_sub(&mean)?;
    let std = ((centred.sqr()? * w)?.sum_all()? / &total)?.sqrt()?;
    Ok(centred.broadcast_div(&(std + 1e-6)?)?)
}

fn mean_of(steps: &[Tensor]) -> Result<Tensor> {
    Ok(Tensor::stack(steps, 0)?.mean_all()?)
}

impl ActorCritic {
    pub fn new(
        agent: PixelAgent,
        cfg: &ActorCriticConfig,
        cip: &CipConfig,
        rssm: &Rssm,
        action: &ActionSpace,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let full_state = agent == PixelAgent::Dreamer || (agent == PixelAgent::Cip && !cip.mask_instead);
        let reads = if full_state { Reads::All } else { Reads::RewardRelevant };
        let input = rssm.feature_dim(match reads {
            Reads::All => &Block::ALL,
            Reads::RewardRelevant => REWARD_RELEVANT,
        });
        let actor_params = Params::new(seed ^ 0xac70);
        let actor = Actor::new(actor_params.builder(device).pp("actor"), input, cfg, action)?;
        let value = Value::new(seed ^ 0xca1e, input, &cfg.hidden, device)?;
        let adam = |lr| AdamConfig { lr, eps: cfg.adam_eps, ..Default::default() };
        let actor_opt = Adam::new(actor_params.vars(), adam(cfg.actor_lr))?;
        let value_opt = Adam::new(value.params.vars(), adam(cfg.value_lr))?;
        let inverse_params = Params::new(seed ^ 0x1e5e);
        let (cip, inverse, inverse_opt) = if agent == PixelAgent::Cip {
            let inverse = if cip.empowerment {
                let target = match action.is_discrete() {
                    true => Target::Categorical(action.dim()),
                    false => Target::Gaussian(action.dim()),
                };
                let vb = inverse_params.builder(device).pp("inverse");
                let input = rssm.feature_dim(&[Block::Ar]);
                Some(InverseDynamics::new(vb, input, target, &cip.inverse_hidden, cip.inverse_min_std)?)
            } else {
                None
            };
            let opt =
                if inverse.is_some() { Some(Adam::new(inverse_params.vars(), adam(cip.inverse_lr))?) } else { None };
            (Some(cip.clone()), inverse, opt)
        } else {
            (None, None, None)
        };
        Ok(ActorCritic {
            cfg: cfg.clone(),
            cip,
            reads,
            actor,
            value,
            inverse,
            actor_params,
            inverse_params,
            actor_opt,
            value_opt,
            inverse_opt,
            updates: 0,
        })
    }

    /// The features the actor and value read.
    pub fn feature(&self, rssm: &Rssm, state: &State) -> Result<Tensor> {
        Ok(match self.reads {
            Reads::All => rssm.feature_all(state)?,
            Reads::RewardRelevant => rssm.feature_sr(state)?,
        })
    }

    /// Roll out `horizon` steps from `start` under the priors, with actions from the actor.
    /// REINFORCE actors see detached features and feed detached actions to the dynamics.
    pub fn imagine(&self, wm: &WorldModel, start: &State, horizon: usize, noise: &mut Noise) -> Result<Imagined> {
        let rssm = &wm.rssm;
        let through = self.actor.through_dynamics();
        let mut out = Imagined {
            states: vec![start.clone()],
            features: Vec::new(),
            samples: Vec::new(),
            rewards: Vec::new(),
            cont: Vec::new(),
        };
        // The actor's gradient flows through the dynamics and the heads to their inputs;
        // the world model's weights get none.
        let dynamics = rssm.frozen();
        let step = dynamics.transition()?;
        let (reward, cont) = (wm.reward.frozen(), wm.cont.as_ref().map(Mlp::frozen));
        for _ in 0..horizon {
            let state = out.states.last().expect("start state");
            let feature = self.feature(rssm, state)?;
            let sample = timed("policy", || {
                self.actor.sample(&if through { feature.clone() } else { feature.detach() }, noise)
            })?;
            let action = if through { sample.action.clone() } else { sample.action.detach() };
            let next = timed("dynamics", || step.imagine(state, &action, noise))?;
            let sr = rssm.feature_sr(&next)?;
            let (r, c) = timed("heads", || -> Result<_> {
                let r = reward.forward(&sr)?.squeeze(1)?;
                let c = match &cont {
                    Some(head) => crate::nn::sigmoid(&head.forward(&sr)?.squeeze(1)?)?,
                    None => r.ones_like()?,
                };
                Ok((r, c))
            })?;
            out.rewards.push(r);
            out.cont.push(c);
            out.features.push(feature);
            out.samples.push(sample);
            out.states.push(next);
        }
        let last = self.feature(rssm, out.states.last().expect("start state"))?;
        out.features.push(last);
        Ok(out)
    }

    /// E_t along an imagined rollout (Eq. 8): log q(a_t | s_t, s_t+1) - log pi(a_t | s_t),
    /// or with `cip.empowerment_estimate = "entropies"` H(pi(. | s_t)) - H(q(. | s_t, s_t+1)).
    /// H(pi) is a categorical actor's exact entropy, and a tanh-Normal's one-sample estimate
    /// -log pi(a_t), whose reparameterised gradient is the entropy's.
    fn empowerment(&self, rssm: &Rssm, traj: &Imagined) -> Result<Option<Vec<Tensor>>> {
        let (Some(q), Some(cip)) = (&self.inverse, &self.cip) else { return Ok(None) };
        // q is fitted on real transitions alone ([`ActorCritic::fit_inverse`]).
        let q = q.frozen();
        let f = |s: &State| -> Result<Tensor> { Ok(rssm.feature_ar(s)?) };
        (0..traj.samples.len())
            .map(|t| {
                let sample = &traj.samples[t];
                let (s, s_next) = (f(&traj.states[t])?, f(&traj.states[t + 1])?);
                Ok(match cip.empowerment_estimate {
                    EmpowermentEstimate::Entropies => {
                        let policy_entropy = match &sample.entropy {
                            Some(h) => h.clone(),
                            None => sample.log_prob.neg()?,
                        };
                        entropy_empowerment(&policy_entropy, &q.entropy(&s, &s_next)?)?
                    }
                    // `model` is state mode's; the config refuses it for pixel agents.
                    EmpowermentEstimate::Sampled => {
                        empowerment(&q.log_prob(&s, &s_next, &sample.action)?, &sample.log_prob)?
                    }
                })
            })
            .collect::<Result<Vec<_>>>()
            .map(Some)
    }

    /// The real transitions of a posterior rollout as q's inputs and targets, (s_t, s_t+1,
    /// a_t) stacked and detached (rows of `prev_actions[t]` are the actions that led to
    /// frame t), with rows taking the swapped blocks of `partner` (one per sequence, the
    /// same at every step).
    fn inverse_data(
        &self,
        rssm: &Rssm,
        posterior: &Rollout,
        prev_actions: &[Tensor],
        partner: Option<&[u32]>,
    ) -> Result<Option<(Tensor, Tensor, Tensor)>> {
        let t_len = posterior.states.len();
        if self.inverse.is_none() || t_len < 2 {
            return Ok(None);
        }
        let view = |s: &State| -> Result<Tensor> {
            let s = match partner {
                Some(p) => swap_blocks(rssm, s, p, SWAPPED)?,
                None => s.clone(),
            };
            Ok(rssm.feature_ar(&s)?.detach())
        };
        let now: Vec<Tensor> = posterior.states[..t_len - 1].iter().map(&view).collect::<Result<_>>()?;
        let next: Vec<Tensor> = posterior.states[1..].iter().map(&view).collect::<Result<_>>()?;
        Ok(Some((Tensor::cat(&now, 0)?, Tensor::cat(&next, 0)?, Tensor::cat(&prev_actions[1..], 0)?)))
    }

    /// `cip.inverse_updates` maximum-likelihood steps of q on real transitions; the first
    /// step's loss goes to `m`.
    fn fit_inverse(&mut self, data: &(Tensor, Tensor, Tensor), m: &mut BTreeMap<String, f32>) -> Result<()> {
        let (Some(q), Some(opt), Some(cip)) = (&self.inverse, self.inverse_opt.as_mut(), &self.cip) else {
            return Ok(());
        };
        let (s, s_next, a) = data;
        for step in 0..cip.inverse_updates {
            let loss = timed("forward", || q.loss(s, s_next, a))?;
            let l = loss.to_scalar::<f32>()?;
            if step == 0 {
                m.insert("inverse_loss".into(), l);
            }
            if !l.is_finite() {
                break;
            }
            let grads = timed("backward", || loss.backward())?;
            timed("adam", || opt.step(&grads))?;
        }
        Ok(())
    }

    /// The imagination start states: every posterior state of the batch, detached, a
    /// fraction `cip.aug_ratio` of them counterfactual (Sec. 4.1); and for the inverse model's
    /// real transitions, each sequence's swap partner.
    fn start_states(&self, rssm: &Rssm, posterior: &Rollout, noise: &mut Noise) -> Result<(State, Option<Vec<u32>>)> {
        let start = State::cat(&posterior.states)?.detach();
        let Some(ratio) = self.cip.as_ref().filter(|c| c.augment && c.aug_ratio > 0.0).map(|c| c.aug_ratio) else {
            return Ok((start, None));
        };
        let start = counterfactual(rssm, &start, ratio, &mut noise.rng)?;
        let sequences = posterior.states[0].h[0].dim(0)?;
        Ok((start, Some(partners(sequences, ratio, &mut noise.rng))))
    }

    /// The imagined rewards, r_t + alpha E_t with the CIP layer's empowerment (Eq. 9).
    fn rewards(&self, rssm: &Rssm, traj: &Imagined, m: &mut Scalars) -> Result<Vec<Tensor>> {
        m.push("imag_reward", &mean_of(&traj.rewards)?);
        let (Some(emp), Some(cip)) = (self.empowerment(rssm, traj)?, &self.cip) else {
            return Ok(traj.rewards.clone());
        };
        m.push("empowerment", &mean_of(&emp)?);
        traj.rewards.iter().zip(&emp).map(|(r, e)| Ok(empowered_reward(r, e, cip.alpha)?)).collect()
    }

    /// The actor's and the value's losses over an imagined rollout (steps weighted by the
    /// chance that the episode still runs), with the metrics that describe them.
    fn losses(&self, traj: &Imagined, rewards: &[Tensor], m: &mut Scalars) -> Result<(Tensor, Tensor)> {
        let (h, n) = (traj.samples.len(), traj.states[0].h[0].dim(0)?);
        // The value and its target over every imagined state in one pass each: (H + 1) x N.
        let features = Tensor::cat(&traj.features, 0)?;
        let (slow, predicted) = timed("value forward", || -> Result<_> {
            let slow = self.value.slow(&features)?.reshape((h + 1, n))?;
            Ok((slow, self.value.online(&features.narrow(0, 0, h * n)?.detach())?.reshape((h, n))?))
        })?;
        let targets: Vec<Tensor> = (0..=h).map(|t| slow.get(t)).collect::<candle_core::Result<_>>()?;
        let returns =
            timed("lambda-returns", || lambda_returns(rewards, &traj.cont, &targets, self.cfg.gamma, self.cfg.lambda))?;
        // w_t = prod_{k < t} c_k: the chance that step t is still inside the episode.
        let mut weights = vec![traj.cont[0].ones_like()?];
        for t in 1..h {
            weights.push((&weights[t - 1] * traj.cont[t - 1].detach())?);
        }
        let w = Tensor::stack(&weights, 0)?;
        let ret = Tensor::stack(&returns, 0)?;
        let log_pi = Tensor::stack(&traj.samples.iter().map(|s| s.log_prob.clone()).collect::<Vec<_>>(), 0)?;
        let entropy = match traj.samples[0].entropy {
            Some(_) => Tensor::stack(
                &traj.samples.iter().map(|s| s.entropy.clone().expect("categorical")).collect::<Vec<_>>(),
                0,
            )?,
            None => log_pi.neg()?,
        };
        let actor_loss = if self.actor.through_dynamics() {
            ((&ret * &w)?.mean_all()? + ((&entropy * &w)?.mean_all()? * self.cfg.entropy)?)?.neg()?
        } else {
            let advantage = standardise(&(&ret - &predicted)?.detach(), &w)?;
            let score = ((&log_pi * &advantage)? + (&entropy * self.cfg.entropy)?)?;
            (score * &w)?.mean_all()?.neg()?
        };
        let value_loss = (((predicted - ret.detach())?.sqr()? * &w)?.mean_all()? * 0.5)?;
        m.push("imag_return", &returns[0].mean_all()?);
        m.push("actor_entropy", &entropy.mean_all()?);
        Ok((actor_loss, value_loss))
    }

    /// One actor, value (and inverse model) update from the posterior rollout of a
    /// world-model batch. Returns the metrics; non-finite losses skip the update.
    /// `prev_actions` (B, T, A) are the batch's actions that led to each frame.
    pub fn update(
        &mut self,
        wm: &WorldModel,
        posterior: &Rollout,
        prev_actions: &Tensor,
        noise: &mut Noise,
    ) -> Result<BTreeMap<String, f32>> {
        let rssm = &wm.rssm;
        let prev_actions = step_actions(prev_actions)?;
        let mut logged = Scalars::new();
        let (start, partner) = timed("swap", || self.start_states(rssm, posterior, noise))?;
        let traj = timed("rollout", || self.imagine(wm, &start, self.cfg.horizon, noise))?;
        let rewards = timed("empowerment", || self.rewards(rssm, &traj, &mut logged))?;
        let (actor_loss, value_loss) = timed("values and returns", || self.losses(&traj, &rewards, &mut logged))?;
        let inverse_data =
            timed("inverse step", || self.inverse_data(rssm, posterior, &prev_actions, partner.as_deref()))?;
        logged.push("actor_loss", &actor_loss);
        logged.push("value_loss", &value_loss);
        let mut m = timed("metrics", || logged.read())?;
        if !m["actor_loss"].is_finite() || !m["value_loss"].is_finite() {
            m.insert("actor_skipped".into(), 1.0);
            return Ok(m);
        }
        let clip = self.cfg.grad_clip;
        let actor_norm = timed("actor step", || clipped_step(&mut self.actor_opt, &actor_loss, clip))?;
        m.insert("actor_grad_norm".into(), actor_norm);
        let value_norm = timed("value step", || clipped_step(&mut self.value_opt, &value_loss, clip))?;
        m.insert("value_grad_norm".into(), value_norm);
        if let Some(data) = &inverse_data {
            timed("inverse step", || self.fit_inverse(data, &mut m))?;
        }
        self.updates += 1;
        if self.updates.is_multiple_of(self.cfg.target_every as u64) {
            self.value.move_target(self.cfg.target_fraction)?;
        }
        Ok(m)
    }

    /// The action for each row of `state`: the mode (`explore` = None) or an exploring one.
    pub fn act(&self, rssm: &Rssm, state: &State, explore: Option<(f64, &mut Noise)>) -> Result<Tensor> {
        let f = self.feature(rssm, state)?;
        Ok(match explore {
            None => self.actor.mode(&f)?,
            Some((amount, noise)) => self.actor.explore(&f, amount, noise)?,
        })
    }
}
