//! SAC and CIP-SAC on state vectors (CIP Algorithm 1, Eq. 4-9).
//!
//! With the causal structure of [`crate::cip::causal`] (weights w, uncontrollable set U):
//!
//! - a fraction `cip.aug_ratio` of each batch is counterfactual: paired transitions swap
//!   (s_i, s'_i) for i in U (Sec. 4.1, Eq. 4);
//! - critic target: r + gamma c (min Q'(s', a') - alpha sum_i w_i log pi(a'_i | s')), a' ~ pi(s');
//! - actor: maximise min Q(s, a) + alpha sum_i w_i (log q(a_i | s, s') - log pi(a_i | s)),
//!   a ~ pi(s), (s, s') the replayed transition (Eq. 6-9); or, with
//!   `cip.empowerment_estimate = "entropies"`, Eq. 5's entropies apart: the actor maximises
//!   min Q + alpha H_w(pi), and the critic's reward is r - alpha H_w(q(.|s, s')); or, with
//!   `"model"`, the same actor objective with s' = s + f(s, a) from a learned forward model
//!   after the sampled a;
//! - q(a | s, s') is Algorithm 1's phi_c, a tanh-Normal trained by max Q_phi_c
//!   ([`super::greedy_inverse`], `cip.inverse_objective = "q"`, the default); or, with
//!   `"likelihood"`, a Gaussian MLP fitted by maximum likelihood on the replayed transitions
//!   (and f, with `"model"`, by least squares), with one Adam.
//!
//! Plain `sac` is the same with w = 1, no swaps and no empowerment term: the actor maximises
//! min Q - alpha log pi. The per-dimension log-probabilities include each dimension's tanh
//! correction, so with w = 1 the weighted entropy is SAC's.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor, Var, D};

use super::config::SacConfig;
use super::critics::TwinQ;
use super::greedy_inverse::GreedyInverse;
use super::policy::{Sample, TanhNormal};
use crate::agent::transitions::Transitions;
use crate::cip::augment::partners;
use crate::cip::causal::{swap_dims, CausalStructure};
use crate::cip::config::{AugmentInto, CipConfig, EmpowermentEstimate, InverseObjective};
use crate::cip::empowerment::{weighted_empowerment, weighted_entropy, ForwardDynamics, InverseDynamics};
use crate::error::{Error, Result};
use crate::nn::dist::Target;
use crate::nn::noise::Noise;
use crate::nn::optim::{Adam, AdamConfig};
use crate::nn::params::Params;
use crate::nn::store::{restore, weights};

/// What CIP-SAC's actor adds to SAC's weighted entropy, and the inverse dynamics model
/// q(a | s, s') it reads (Eq. 5-9): one variant per `cip.empowerment`,
/// `cip.empowerment_estimate` and `cip.inverse_objective`.
pub enum Empowerment {
    /// Plain SAC, or CIP-SAC without empowerment: the actor's bonus is H_w(pi) alone.
    Off,
    /// Eq. 8 sampled: sum_i w_i (log q(a_i | s, s') - log pi(a_i | s)), (s, s') replayed, q
    /// fitted by maximum likelihood on the replay.
    Sampled { q: InverseDynamics, params: Params, opt: Adam },
    /// The same with s' = s + f(s, a) of a forward model after the actor's own action; q is
    /// fitted on the model's s' after the replayed one, f by least squares (one Adam).
    Model { q: InverseDynamics, forward: ForwardDynamics, params: Params, opt: Adam },
    /// Eq. 5's entropies apart: H_w(pi) in the actor, -alpha H_w(q(. | s, s')) in the reward.
    Entropies { q: InverseDynamics, params: Params, opt: Adam },
    /// Algorithm 1's phi_c, trained by max Q_phi_c with critics of its own.
    Greedy { phi: GreedyInverse, opt: Adam },
}

pub struct Sac {
    pub cfg: SacConfig,
    /// The CIP settings for `cip_sac`; None for plain SAC.
    pub cip: Option<CipConfig>,
    pub actor: TanhNormal,
    pub critics: TwinQ,
    pub empowerment: Empowerment,
    pub actor_params: Params,
    log_alpha: Var,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub alpha_opt: Option<Adam>,
    pub updates: u64,
}

impl Empowerment {
    fn new(cfg: &SacConfig, cip: Option<&CipConfig>, dims: (usize, usize), seed: u64, device: &Device) -> Result<Self> {
        let (state_dim, action_dim) = dims;
        let Some(c) = cip.filter(|c| c.empowerment) else { return Ok(Empowerment::Off) };
        let adam = AdamConfig { lr: cfg.lr, ..Default::default() };
        if c.inverse_objective == InverseObjective::Q {
            let phi = GreedyInverse::new(seed ^ 0x5ac3, device, state_dim, action_dim, &cfg.hidden, 1e-4)?;
            let opt = Adam::new(phi.vars(), adam)?;
            return Ok(Empowerment::Greedy { phi, opt });
        }
        let params = Params::new(seed ^ 0x5ac2);
        let vb = params.builder(device);
        let target = Target::Gaussian(action_dim);
        let q = InverseDynamics::new(vb.pp("inverse"), state_dim, target, &cfg.hidden, c.inverse_min_std)?;
        Ok(match c.empowerment_estimate {
            EmpowermentEstimate::Model => {
                let forward = ForwardDynamics::new(vb.pp("forward"), state_dim, action_dim, &cfg.hidden)?;
                let opt = Adam::new(params.vars(), adam)?;
                Empowerment::Model { q, forward, params, opt }
            }
            EmpowermentEstimate::Entropies => {
                let opt = Adam::new(params.vars(), adam)?;
                Empowerment::Entropies { q, params, opt }
            }
            EmpowermentEstimate::Sampled => {
                let opt = Adam::new(params.vars(), adam)?;
                Empowerment::Sampled { q, params, opt }
            }
        })
    }

    /// The checkpoint files of the inverse model (and phi_c's critics, or the forward model).
    pub fn files(&self) -> Result<Vec<(&'static str, HashMap<String, Tensor>)>> {
        Ok(match self {
            Empowerment::Off => Vec::new(),
            Empowerment::Sampled { params, opt, .. }
            | Empowerment::Model { params, opt, .. }
            | Empowerment::Entropies { params, opt, .. } => {
                vec![("inverse", weights(params)), ("inverse_adam", opt.state()?)]
            }
            Empowerment::Greedy { phi, opt } => vec![
                ("inverse", weights(&phi.q_params)),
                ("inverse_critics", weights(&phi.critics.params)),
                ("inverse_critic_targets", weights(&phi.critics.target_params)),
                ("inverse_adam", opt.state()?),
            ],
        })
    }

    /// Load what [`Empowerment::files`] wrote, each file from `read`.
    fn restore(&mut self, read: &dyn Fn(&str) -> Result<HashMap<String, Tensor>>, what: &Path) -> Result<()> {
        match self {
            Empowerment::Off => {}
            Empowerment::Sampled { params, opt, .. }
            | Empowerment::Model { params, opt, .. }
            | Empowerment::Entropies { params, opt, .. } => {
                restore(params, &read("inverse")?, what)?;
                opt.load_state(&read("inverse_adam")?)?;
            }
            Empowerment::Greedy { phi, opt } => {
                restore(&phi.q_params, &read("inverse")?, what)?;
                restore(&phi.critics.params, &read("inverse_critics")?, what)?;
                restore(&phi.critics.target_params, &read("inverse_critic_targets")?, what)?;
                opt.load_state(&read("inverse_adam")?)?;
            }
        }
        Ok(())
    }

    /// H_w(q(. | s, s')), detached, of Eq. 5's entropies apart (None for the other variants):
    /// the reward pays -alpha times it.
    fn inverse_entropy(&self, b: &Transitions, w: &Tensor) -> Result<Option<Tensor>> {
        let Empowerment::Entropies { q, .. } = self else { return Ok(None) };
        Ok(Some(q.entropy_dims(&b.s, &b.s_next)?.broadcast_mul(w)?.sum(D::Minus1)?.detach()))
    }

    /// The actor's bonus at (s, a ~ pi): sum_i w_i (log q(a_i | s, s') - log pi(a_i | s)), or
    /// H_w(pi) without an inverse model to score a (Off, Entropies). Logs E as `empowerment`.
    fn bonus(&self, b: &Transitions, now: &Sample, w: &Tensor, m: &mut Metrics) -> Result<Tensor> {
        let log_pi = now.log_prob_dims.as_ref().expect("tanh-Normal");
        let log_q = match self {
            Empowerment::Off | Empowerment::Entropies { .. } => None,
            // The actor's step moves the policy alone: q (and f) are read through detached weights.
            Empowerment::Sampled { q, .. } => Some(q.frozen().log_prob_dims(&b.s, &b.s_next, &now.action)?),
            Empowerment::Model { q, forward, .. } => {
                Some(q.frozen().log_prob_dims(&b.s, &forward.predict(&b.s, &now.action)?, &now.action)?)
            }
            Empowerment::Greedy { phi, .. } => Some(phi.log_prob_dims(&b.s, &b.s_next, &now.action)?),
        };
        let Some(log_q) = log_q else { return Ok(weighted_entropy(log_pi, w)?) };
        let e = weighted_empowerment(&log_q, log_pi, w)?;
        m.insert("empowerment".into(), e.mean_all()?.to_scalar()?);
        Ok(e)
    }
}

/// What the critic's and the actor's steps of one update read: the (augmented) batch, the
/// weights w, the temperature alpha and, for Eq. 5's entropies, H_w(q(. | s, s')).
struct StepInputs<'a> {
    batch: &'a Transitions,
    w: &'a Tensor,
    alpha: f64,
    h_q: Option<Tensor>,
}

/// Losses and estimates of one update, by name.
pub type Metrics = BTreeMap<String, f32>;

impl Sac {
    pub fn new(
        cfg: &SacConfig,
        cip: Option<&CipConfig>,
        state_dim: usize,
        action_dim: usize,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let actor_params = Params::new(seed ^ 0x5ac0);
        let actor =
            TanhNormal::new(actor_params.builder(device).pp("actor"), state_dim, &cfg.hidden, action_dim, 1e-4)?;
        let critics = TwinQ::new(seed ^ 0x5ac1, device, state_dim + action_dim, &cfg.hidden)?;
        let empowerment = Empowerment::new(cfg, cip, (state_dim, action_dim), seed, device)?;
        let adam = AdamConfig { lr: cfg.lr, ..Default::default() };
        let actor_opt = Adam::new(actor_params.vars(), adam)?;
        let critic_opt = Adam::new(critics.params.vars(), adam)?;
        let log_alpha = Var::from_tensor(&Tensor::new(&[cfg.alpha.ln() as f32], device)?)?;
        let alpha_opt = match cfg.auto_alpha {
            true => Some(Adam::new(vec![("log_alpha".into(), log_alpha.clone())], adam)?),
            false => None,
        };
        Ok(Sac {
            cfg: cfg.clone(),
            cip: cip.cloned(),
            actor,
            critics,
            empowerment,
            actor_params,
            log_alpha,
            actor_opt,
            critic_opt,
            alpha_opt,
            updates: 0,
        })
    }

    /// Every tensor a checkpoint must hold to continue training exactly, by file: the
    /// weights and targets, every Adam's moments, alpha, and the inverse model's.
    pub fn files(&self) -> Result<Vec<(&'static str, HashMap<String, Tensor>)>> {
        let alpha = HashMap::from([("log_alpha".to_string(), self.log_alpha.as_tensor().clone())]);
        let mut files = vec![
            ("actor", weights(&self.actor_params)),
            ("critics", weights(&self.critics.params)),
            ("critic_targets", weights(&self.critics.target_params)),
            ("actor_adam", self.actor_opt.state()?),
            ("critics_adam", self.critic_opt.state()?),
            ("alpha", alpha),
        ];
        if let Some(opt) = &self.alpha_opt {
            files.push(("alpha_adam", opt.state()?));
        }
        files.extend(self.empowerment.files()?);
        Ok(files)
    }

    /// Load what [`Sac::files`] wrote, each file from `read`; `what` names the checkpoint in
    /// errors. A missing or mis-shaped tensor is an error that names the checkpoint.
    pub fn restore(&mut self, read: &dyn Fn(&str) -> Result<HashMap<String, Tensor>>, what: &Path) -> Result<()> {
        restore(&self.actor_params, &read("actor")?, what)?;
        restore(&self.critics.params, &read("critics")?, what)?;
        restore(&self.critics.target_params, &read("critic_targets")?, what)?;
        self.actor_opt.load_state(&read("actor_adam")?)?;
        self.critic_opt.load_state(&read("critics_adam")?)?;
        let alpha = read("alpha")?;
        let log_alpha =
            alpha.get("log_alpha").ok_or_else(|| Error::Msg(format!("{}: no log_alpha", what.display())))?;
        self.log_alpha.set(log_alpha)?;
        if let Some(opt) = self.alpha_opt.as_mut() {
            opt.load_state(&read("alpha_adam")?)?;
        }
        self.empowerment.restore(read, what)
    }

    pub fn alpha(&self) -> Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64)
    }

    /// The weights (A,) the entropy and empowerment use: causal ones, or all 1.
    fn weights(&self, causal: &CausalStructure, device: &Device) -> Result<Tensor> {
        let on = self.cip.as_ref().is_some_and(|c| c.causal_weights);
        let w: Vec<f32> = if on { causal.weights.clone() } else { vec![1.0; causal.weights.len()] };
        Ok(Tensor::from_vec(w, causal.weights.len(), device)?)
    }

    /// The batch with `cip.aug_ratio` of its rows made counterfactual (Sec. 4.1), unless the
    /// counterfactuals go into the causal buffer instead (`cip.augment_into`).
    fn augment(&self, batch: &Transitions, causal: &CausalStructure, noise: &mut Noise) -> Result<Transitions> {
        let Some(c) = self.cip.as_ref().filter(|c| {
            c.augment && c.augment_into == AugmentInto::Batch && c.aug_ratio > 0.0 && !causal.uncontrollable.is_empty()
        }) else {
            return Ok(batch.clone());
        };
        let partner = partners(batch.s.dim(0)?, c.aug_ratio, &mut noise.rng);
        let (s, s_next) = swap_dims(&batch.s, &batch.s_next, &partner, &causal.uncontrollable)?;
        Ok(Transitions { s, s_next, ..batch.clone() })
    }

    /// The critics' step toward r + gamma c (min Q'(s', a') - alpha sum_i w_i log pi(a'_i | s')),
    /// a' ~ pi(s'). Returns the loss and Q1(s, a).
    fn critic_step(&mut self, x: &StepInputs, noise: &mut Noise) -> Result<(Tensor, Tensor)> {
        let (b, w, alpha) = (x.batch, x.w, x.alpha);
        let r = match &x.h_q {
            Some(h) => (&b.r - (h * alpha)?)?,
            None => b.r.clone(),
        };
        let next = self.actor.sample(&b.s_next, noise)?;
        let soft = (self.critics.target.min(&b.s_next, &next.action)?
            + (weighted_entropy(next.log_prob_dims.as_ref().expect("tanh-Normal"), w)? * alpha)?)?;
        let target = (r + ((&b.cont * self.cfg.gamma)? * soft)?)?.detach();
        let (loss, q1, grads) = self.critics.loss_and_grads(&b.s, &b.a, &target)?;
        self.critic_opt.step(&grads)?;
        Ok((loss, q1))
    }

    /// The actor's step on min Q(s, a) + alpha * bonus, a ~ pi(s) (Eq. 9). Returns the loss
    /// and the plain entropy estimate -sum_i log pi(a_i | s).
    fn actor_step(&mut self, x: &StepInputs, noise: &mut Noise, m: &mut Metrics) -> Result<(Tensor, Tensor)> {
        let (b, w, alpha) = (x.batch, x.w, x.alpha);
        let now = self.actor.sample(&b.s, noise)?;
        let bonus = self.empowerment.bonus(b, &now, w, m)?;
        if let Some(h_q) = &x.h_q {
            // Eq. 5: E = H_w(pi) - H_w(q), logged as the other estimates are.
            m.insert("empowerment".into(), (&bonus - h_q)?.mean_all()?.to_scalar()?);
        }
        // -(mean min Q(s, a) + alpha mean bonus), with min Q's gradient through a from the critics.
        let (min_q, dq_da) = self.critics.online.min_and_action_grad(&b.s, &now.action)?;
        let bonus = (bonus * alpha)?.mean_all()?;
        let surrogate = ((&now.action * dq_da)?.sum_all()? + &bonus)?.neg()?;
        self.actor_opt.step(&surrogate.backward()?)?;
        let loss = (min_q.mean_all()? + bonus.detach())?.neg()?;
        let log_pi = now.log_prob_dims.as_ref().expect("tanh-Normal");
        Ok((loss, weighted_entropy(log_pi, &w.ones_like()?)?.mean_all()?))
    }

    /// J(alpha) = E[-alpha (log pi + target entropy)] = alpha (H - target), target -|A|.
    fn alpha_step(&mut self, entropy: &Tensor, action_dim: usize) -> Result<()> {
        let Some(opt) = self.alpha_opt.as_mut() else { return Ok(()) };
        let gap = (entropy.detach() - -(action_dim as f64))?;
        let loss = (self.log_alpha.as_tensor().exp()?.squeeze(0)? * gap)?;
        opt.step(&loss.backward()?)?;
        Ok(())
    }

    /// The inverse model's step on the real batch: maximum likelihood (with the forward
    /// model's fit), or Algorithm 1 Step 3's Bellman step of Q_phi_c and phi_c's max Q_phi_c.
    fn inverse_step(
        &mut self,
        batch: &Transitions,
        w: &Tensor,
        alpha: f64,
        noise: &mut Noise,
        m: &mut Metrics,
    ) -> Result<()> {
        match &mut self.empowerment {
            Empowerment::Off => {}
            Empowerment::Sampled { q, opt, .. } | Empowerment::Entropies { q, opt, .. } => {
                let loss = q.loss(&batch.s, &batch.s_next, &batch.a)?;
                m.insert("inverse_loss".into(), loss.to_scalar()?);
                opt.step(&loss.backward()?)?;
            }
            Empowerment::Model { q, forward, opt, .. } => {
                // q reads the s' it will be asked about in the actor's step: the model's,
                // after the replayed action.
                let (prediction, fit) = forward.fit(&batch.s, &batch.a, &batch.s_next)?;
                let loss = q.loss(&batch.s, &prediction, &batch.a)?;
                m.insert("inverse_loss".into(), loss.to_scalar()?);
                m.insert("forward_loss".into(), fit.to_scalar()?);
                opt.step(&(loss + fit)?.backward()?)?;
            }
            Empowerment::Greedy { phi, opt } => {
                let next = self.actor.sample(&batch.s_next, noise)?.action;
                let (grads, q_loss, phi_loss) = phi.grads(batch, &next, w, alpha, self.cfg.gamma, noise)?;
                m.insert("inverse_q_loss".into(), q_loss.to_scalar()?);
                m.insert("inverse_actor_loss".into(), phi_loss.to_scalar()?);
                opt.step(&grads)?;
            }
        }
        Ok(())
    }

    /// One update of the critics, the actor, alpha and the inverse model; the targets move
    /// every `sac.target_every` updates.
    pub fn update(&mut self, batch: &Transitions, causal: &CausalStructure, noise: &mut Noise) -> Result<Metrics> {
        let mut m = Metrics::new();
        let w = self.weights(causal, batch.s.device())?;
        let alpha = self.alpha()?;
        let b = self.augment(batch, causal, noise)?;
        let x = StepInputs { h_q: self.empowerment.inverse_entropy(&b, &w)?, batch: &b, w: &w, alpha };
        let (critic_loss, q1) = self.critic_step(&x, noise)?;
        let (actor_loss, entropy) = self.actor_step(&x, noise, &mut m)?;
        self.alpha_step(&entropy, w.dim(0)?)?;
        self.inverse_step(batch, &w, alpha, noise, &mut m)?;
        self.updates += 1;
        if self.updates.is_multiple_of(self.cfg.target_every as u64) {
            self.critics.move_target(self.cfg.tau)?;
            if let Empowerment::Greedy { phi, .. } = &self.empowerment {
                phi.critics.move_target(self.cfg.tau)?;
            }
        }
        m.insert("critic_loss".into(), critic_loss.to_scalar()?);
        m.insert("actor_loss".into(), actor_loss.to_scalar()?);
        m.insert("q".into(), q1.mean_all()?.to_scalar()?);
        m.insert("entropy".into(), entropy.to_scalar()?);
        m.insert("alpha".into(), alpha as f32);
        Ok(m)
    }

    /// Actions for states (n, S): sampled (`explore`) or the mode tanh(mean).
    /// Where the networks run.
    pub fn device(&self) -> &Device {
        self.log_alpha.device()
    }

    pub fn act(&self, s: &Tensor, explore: Option<&mut Noise>) -> Result<Tensor> {
        let s = &s.to_device(self.device())?;
        Ok(match explore {
            Some(noise) => self.actor.sample(s, noise)?.action.detach(),
            None => self.actor.mode(s)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    #[test]
    fn with_all_weights_one_the_weighted_entropy_is_sacs() {
        let params = Params::new(0);
        let pi = TanhNormal::new(params.builder(&Device::Cpu), 3, &[8], 2, 1e-4).unwrap();
        let mut noise = Noise::new(1);
        let s = noise.normal(&(5, 3).into(), &Device::Cpu).unwrap();
        let sample = pi.sample(&s, &mut noise).unwrap();
        let ones = Tensor::ones(2, DType::F32, &Device::Cpu).unwrap();
        let weighted =
            weighted_entropy(sample.log_prob_dims.as_ref().unwrap(), &ones).unwrap().to_vec1::<f32>().unwrap();
        let sac = sample.log_prob.neg().unwrap().to_vec1::<f32>().unwrap();
        for (a, b) in weighted.iter().zip(&sac) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }
}
