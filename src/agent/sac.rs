//! SAC and CIP-SAC on state vectors (CIP Algorithm 1, Eq. 4-9).
//!
//! Plain `sac` is SAC as Haarnoja et al. (2018b) define it: twin critics with Polyak targets,
//! a tanh-Normal actor trained through its reparameterised samples, and a temperature alpha
//! tuned towards the target entropy -|A|.
//!
//! `cip_sac` adds, with the causal structure of [`crate::cip::causal`] (weights w):
//!
//! - critic target (Eq. 9): r + gamma c (min Q'(s', a') + alpha E(s')), a' ~ pi(s'), with
//!   E(s') = H_w(pi(. | s')) - H_w(q(. | s, s')) as [`soft_target`] estimates it;
//! - actor (Eq. 8-9): maximise min Q(s, a) + alpha sum_i w_i (log q(a_i | s, s') - log pi(a_i | s)),
//!   a ~ pi(s), (s, s') the replayed transition;
//! - q(a | s, s') is Algorithm 1's phi_c ([`super::greedy_inverse`]), trained by max Q_phi_c.
//!
//! The counterfactual swaps (Sec. 4.1) feed the local causal buffer D_c, not these batches
//! (`train::state_run`): Step 3 samples SAC's batches from the replay D of real transitions.
//! With `cip.empowerment = false` ("w/o Emp") the terms in q go and H_w(pi) stays. The
//! per-dimension log-probabilities include each dimension's tanh correction, so with w = 1
//! the weighted entropy is SAC's.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use candle_core::{Device, Tensor, Var};

use super::config::SacConfig;
use super::critics::TwinQ;
use super::greedy_inverse::GreedyInverse;
use super::policy::TanhNormal;
use crate::agent::transitions::Transitions;
use crate::cip::causal::CausalStructure;
use crate::cip::config::CipConfig;
use crate::cip::empowerment::{weighted_empowerment, weighted_entropy};
use crate::error::{Error, Result};
use crate::nn::noise::Noise;
use crate::nn::optim::{Adam, AdamConfig};
use crate::nn::params::Params;
use crate::nn::store::{restore, weights};

/// Algorithm 1's inverse dynamics model phi_c, with its own critics, and their Adam.
pub struct Inverse {
    pub phi: GreedyInverse,
    opt: Adam,
}

pub struct Sac {
    pub cfg: SacConfig,
    /// The CIP settings for `cip_sac`; None for plain SAC.
    pub cip: Option<CipConfig>,
    pub actor: TanhNormal,
    pub critics: TwinQ,
    /// phi_c where the causal action empowerment is on (`cip_sac`, `cip.empowerment`).
    pub inverse: Option<Inverse>,
    pub actor_params: Params,
    log_alpha: Var,
    pub actor_opt: Adam,
    pub critic_opt: Adam,
    pub alpha_opt: Option<Adam>,
    pub updates: u64,
}

/// Eq. 9's critic target, r + gamma c (min Q'(s', a') + alpha E(s')), from what one replayed
/// transition (s, a, r, s', c) holds:
///
/// - E(s') = H_w(pi(. | s')) - H_w(q(. | s', s'')) (Eq. 5-7);
/// - H_w(pi(. | s')) is estimated by -sum_i w_i log pi(a'_i | s') at the a' ~ pi(s') the target
///   already draws (SAC's own entropy estimate, weighted);
/// - H_w(q(. | s', s'')) would need s'', which no transition holds; Eq. 9 writes this entropy
///   at (s_t, s_t+1), so it is H_w(q(. | s, s')) of the same transition, estimated by
///   -sum_i w_i log q(a~_i | s, s') at a~ ~ q(. | s, s').
///
/// `log_pi_next` and `log_q` are per-dimension (B, A), `w` is (A,); without `log_q` (SAC, or
/// "w/o Emp") E is the weighted entropy alone, and with w = 1 the target is SAC's.
pub fn soft_target(
    transition: (&Tensor, &Tensor),
    min_q_next: &Tensor,
    log_pi_next: &Tensor,
    log_q: Option<&Tensor>,
    w: &Tensor,
    (gamma, alpha): (f64, f64),
) -> Result<Tensor> {
    let (r, cont) = transition;
    let mut e = weighted_entropy(log_pi_next, w)?;
    if let Some(log_q) = log_q {
        e = (e - weighted_entropy(log_q, w)?)?;
    }
    let soft = (min_q_next + (e * alpha)?)?;
    Ok((r + ((cont * gamma)? * soft)?)?.detach())
}

impl Inverse {
    fn new(cfg: &SacConfig, dims: (usize, usize), seed: u64, device: &Device) -> Result<Self> {
        let phi = GreedyInverse::new(seed ^ 0x5ac3, device, dims.0, dims.1, &cfg.hidden, 1e-4)?;
        let opt = Adam::new(phi.vars(), AdamConfig { lr: cfg.lr, ..Default::default() })?;
        Ok(Inverse { phi, opt })
    }

    /// The checkpoint files of phi_c, its critics and their targets, and their Adam.
    fn files(&self) -> Result<Vec<(&'static str, HashMap<String, Tensor>)>> {
        Ok(vec![
            ("inverse", weights(&self.phi.q_params)),
            ("inverse_critics", weights(&self.phi.critics.params)),
            ("inverse_critic_targets", weights(&self.phi.critics.target_params)),
            ("inverse_adam", self.opt.state()?),
        ])
    }

    /// Load what [`Inverse::files`] wrote, each file from `read`.
    fn restore(&mut self, read: &dyn Fn(&str) -> Result<HashMap<String, Tensor>>, what: &Path) -> Result<()> {
        restore(&self.phi.q_params, &read("inverse")?, what)?;
        restore(&self.phi.critics.params, &read("inverse_critics")?, what)?;
        restore(&self.phi.critics.target_params, &read("inverse_critic_targets")?, what)?;
        self.opt.load_state(&read("inverse_adam")?)
    }
}

/// What the critic's and the actor's steps of one update read: the batch, the weights w (A,), the
/// temperature alpha, and phi_c where the empowerment term applies.
struct StepInputs<'a> {
    batch: &'a Transitions,
    w: &'a Tensor,
    alpha: f64,
    phi: Option<&'a GreedyInverse>,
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
        let inverse = match cip.is_some_and(|c| c.empowerment) {
            true => Some(Inverse::new(cfg, (state_dim, action_dim), seed, device)?),
            false => None,
        };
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
            inverse,
            actor_params,
            log_alpha,
            actor_opt,
            critic_opt,
            alpha_opt,
            updates: 0,
        })
    }

    /// Every tensor a checkpoint must hold to continue training exactly, by file: the
    /// weights and targets, every Adam's moments, alpha, and phi_c's.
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
        if let Some(inverse) = &self.inverse {
            files.extend(inverse.files()?);
        }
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
        match self.inverse.as_mut() {
            Some(inverse) => inverse.restore(read, what),
            None => Ok(()),
        }
    }

    pub fn alpha(&self) -> Result<f64> {
        Ok(self.log_alpha.as_tensor().exp()?.to_vec1::<f32>()?[0] as f64)
    }

    /// The weights (A,) the entropy and empowerment use: the causal ones (all 1 for SAC, and
    /// for `cip_sac` until its first discovery).
    fn action_weights(causal: &CausalStructure, device: &Device) -> Result<Tensor> {
        Ok(Tensor::from_vec(causal.weights.clone(), causal.weights.len(), device)?)
    }

    /// The critics' step toward [`soft_target`] (Eq. 9). Returns the loss and Q1(s, a).
    fn critic_step(&mut self, x: &StepInputs, noise: &mut Noise, m: &mut Metrics) -> Result<(Tensor, Tensor)> {
        let b = x.batch;
        let next = self.actor.sample(&b.s_next, noise)?;
        let min_q_next = self.critics.target.min(&b.s_next, &next.action)?;
        let log_q = match x.phi {
            Some(phi) => {
                let log_q = phi.sample_log_prob_dims(&b.s, &b.s_next, noise)?;
                m.insert("inverse_entropy".into(), weighted_entropy(&log_q, x.w)?.mean_all()?.to_scalar()?);
                Some(log_q)
            }
            None => None,
        };
        let log_pi_next = next.log_prob_dims.as_ref().expect("tanh-Normal");
        let target =
            soft_target((&b.r, &b.cont), &min_q_next, log_pi_next, log_q.as_ref(), x.w, (self.cfg.gamma, x.alpha))?;
        let (loss, q1, grads) = self.critics.loss_and_grads(&b.s, &b.a, &target)?;
        self.critic_opt.step(&grads)?;
        Ok((loss, q1))
    }

    /// The actor's step on min Q(s, a) + alpha * bonus, a ~ pi(s) (Eq. 9), the bonus Eq. 8's
    /// sum_i w_i (log q(a_i | s, s') - log pi(a_i | s)) with phi_c, or H_w(pi) without it.
    /// Returns the loss and the plain entropy estimate -sum_i log pi(a_i | s).
    fn actor_step(&mut self, x: &StepInputs, noise: &mut Noise, m: &mut Metrics) -> Result<(Tensor, Tensor)> {
        let b = x.batch;
        let now = self.actor.sample(&b.s, noise)?;
        let log_pi = now.log_prob_dims.as_ref().expect("tanh-Normal");
        let bonus = match x.phi {
            Some(phi) => {
                let e = weighted_empowerment(&phi.log_prob_dims(&b.s, &b.s_next, &now.action)?, log_pi, x.w)?;
                m.insert("empowerment".into(), e.mean_all()?.to_scalar()?);
                e
            }
            None => weighted_entropy(log_pi, x.w)?,
        };
        // -(mean min Q(s, a) + alpha mean bonus), with min Q's gradient through a from the critics.
        let (min_q, dq_da) = self.critics.online.min_and_action_grad(&b.s, &now.action)?;
        let bonus = (bonus * x.alpha)?.mean_all()?;
        let surrogate = ((&now.action * dq_da)?.sum_all()? + &bonus)?.neg()?;
        self.actor_opt.step(&surrogate.backward()?)?;
        let loss = (min_q.mean_all()? + bonus.detach())?.neg()?;
        Ok((loss, weighted_entropy(log_pi, &x.w.ones_like()?)?.mean_all()?))
    }

    /// J(alpha) = E[-alpha (log pi + target entropy)] = alpha (H - target), target -|A|.
    fn alpha_step(&mut self, entropy: &Tensor, action_dim: usize) -> Result<()> {
        let Some(opt) = self.alpha_opt.as_mut() else { return Ok(()) };
        let gap = (entropy.detach() - -(action_dim as f64))?;
        let loss = (self.log_alpha.as_tensor().exp()?.squeeze(0)? * gap)?;
        opt.step(&loss.backward()?)?;
        Ok(())
    }

    /// Algorithm 1 Step 3's Bellman step of Q_phi_c and phi_c's max Q_phi_c, on the batch.
    fn inverse_step(
        &mut self,
        b: &Transitions,
        w: &Tensor,
        alpha: f64,
        noise: &mut Noise,
        m: &mut Metrics,
    ) -> Result<()> {
        let Some(inverse) = self.inverse.as_mut() else { return Ok(()) };
        let next = self.actor.sample(&b.s_next, noise)?.action;
        let (grads, q_loss, phi_loss) = inverse.phi.grads(b, &next, w, alpha, self.cfg.gamma, noise)?;
        m.insert("inverse_q_loss".into(), q_loss.to_scalar()?);
        m.insert("inverse_actor_loss".into(), phi_loss.to_scalar()?);
        inverse.opt.step(&grads)?;
        Ok(())
    }

    /// One update of the critics, the actor, alpha and phi_c on a batch of real transitions;
    /// the targets move every `sac.target_every` updates. phi_c trains from the first update;
    /// its terms join the critic's target and the actor's bonus once the first discovery has
    /// given the causal policy its weights (Algorithm 1's Step 3 reads Step 2's M^{a->r}):
    /// until then `cip_sac` is SAC.
    pub fn update(&mut self, batch: &Transitions, causal: &CausalStructure, noise: &mut Noise) -> Result<Metrics> {
        let mut m = Metrics::new();
        let w = Self::action_weights(causal, batch.s.device())?;
        let alpha = self.alpha()?;
        // phi_c is lent to the critic's and the actor's steps, which borrow self mutably for
        // their optimisers, and put back before its own step.
        let inverse = self.inverse.take();
        let phi = inverse.as_ref().filter(|_| causal.discovered()).map(|i| &i.phi);
        let x = StepInputs { batch, w: &w, alpha, phi };
        let steps = self.critic_step(&x, noise, &mut m).and_then(|critic| {
            let actor = self.actor_step(&x, noise, &mut m)?;
            Ok((critic, actor))
        });
        self.inverse = inverse;
        let ((critic_loss, q1), (actor_loss, entropy)) = steps?;
        self.alpha_step(&entropy, w.dim(0)?)?;
        self.inverse_step(batch, &w, alpha, noise, &mut m)?;
        self.updates += 1;
        if self.updates.is_multiple_of(self.cfg.target_every as u64) {
            self.critics.move_target(self.cfg.tau)?;
            if let Some(inverse) = &self.inverse {
                inverse.phi.critics.move_target(self.cfg.tau)?;
            }
        }
        m.insert("critic_loss".into(), critic_loss.to_scalar()?);
        m.insert("actor_loss".into(), actor_loss.to_scalar()?);
        m.insert("q".into(), q1.mean_all()?.to_scalar()?);
        m.insert("entropy".into(), entropy.to_scalar()?);
        m.insert("alpha".into(), alpha as f32);
        Ok(m)
    }

    /// Where the networks run.
    pub fn device(&self) -> &Device {
        self.log_alpha.device()
    }

    /// Actions for states (n, S): sampled (`explore`) or the mode tanh(mean).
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

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    fn t2(v: &[[f32; 2]; 2]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn the_eq_9_target_matches_a_hand_computation() {
        // Two transitions, two action dimensions, w = (1.5, 0.5), gamma 0.9, alpha 0.2.
        let (r, cont, min_q) = (t(&[1.0, -0.5]), t(&[1.0, 0.0]), t(&[10.0, 4.0]));
        let log_pi = t2(&[[-1.0, -2.0], [0.5, -0.5]]);
        let log_q = t2(&[[0.2, -0.4], [1.0, 1.0]]);
        let w = t(&[1.5, 0.5]);
        let y = soft_target((&r, &cont), &min_q, &log_pi, Some(&log_q), &w, (0.9, 0.2)).unwrap();
        // Row 0: H_w(pi) = 1.5 + 1.0 = 2.5, H_w(q) = -0.3 + 0.2 = -0.1, E = 2.6;
        //        y = 1 + 0.9 (10 + 0.2 * 2.6) = 10.468. Row 1 ends (c = 0): y = r = -0.5.
        let y = y.to_vec1::<f32>().unwrap();
        assert!((y[0] - 10.468).abs() < 1e-5 && y[1] == -0.5, "{y:?}");
        // Without q ("w/o Emp", or SAC with w = 1): E = H_w(pi), and with w = 1 SAC's target
        // r + gamma c (min Q' - alpha log pi(a' | s')) = 1 + 0.9 (10 + 0.2 * 3) = 10.54.
        let ones = t(&[1.0, 1.0]);
        let sac = soft_target((&r, &cont), &min_q, &log_pi, None, &ones, (0.9, 0.2)).unwrap();
        assert!((sac.to_vec1::<f32>().unwrap()[0] - 10.54).abs() < 1e-5);
    }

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
