//! Action distributions for the actors: a tanh-squashed diagonal Normal
//! for continuous actions, trained by backpropagation through its reparameterised samples,
//! and a one-hot categorical for discrete ones (REINFORCE, or straight-through gradients).
//! Noise comes from the seeded [`Noise`] source.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::config::ActorCriticConfig;
use crate::env::ActionSpace;
use crate::nn::noise::Noise;
use crate::nn::{log_softmax, softplus, Act, Mlp};

/// log(1 - tanh(u)^2), computed stably as 2 (log 2 - u - softplus(-2u)).
fn log_tanh_jacobian(u: &Tensor) -> Result<Tensor> {
    ((softplus(&(u * -2.0)?)?.neg()? - u)? + std::f64::consts::LN_2)? * 2.0
}

/// atanh(a) of actions clipped to 1 - `margin` in magnitude.
pub fn atanh(a: &Tensor, margin: f64) -> Result<Tensor> {
    let a = a.clamp(-1.0 + margin, 1.0 - margin)?;
    ((&a + 1.0)?.log()? - (a.neg()? + 1.0)?.log()?)? * 0.5
}

/// A sampled action with its log-probability, per dimension where that is defined.
pub struct Sample {
    /// The action the env takes: in [-1, 1] for tanh-Normal, one-hot for categorical.
    pub action: Tensor,
    /// log pi(a | s) summed over dimensions, shape (B,).
    pub log_prob: Tensor,
    /// Per-dimension log-probabilities (B, A) of the factorised tanh-Normal (with each
    /// dimension's tanh correction), for the causally weighted entropy (Eq. 6).
    pub log_prob_dims: Option<Tensor>,
    /// Entropy of the categorical distribution (B,), for the entropy bonus.
    pub entropy: Option<Tensor>,
}

/// pi(a | s) = tanh(N(mean(s), std(s))), std = softplus(.) + min_std.
pub struct TanhNormal {
    net: Mlp,
    dim: usize,
    min_std: f64,
}

impl TanhNormal {
    pub fn new(vb: VarBuilder, input: usize, hidden: &[usize], dim: usize, min_std: f64) -> Result<Self> {
        Ok(TanhNormal { net: Mlp::new(vb, input, hidden, 2 * dim, Act::Elu)?, dim, min_std })
    }

    /// The same policy with detached weights (phi_c as the actor's step reads it).
    pub fn frozen(&self) -> TanhNormal {
        TanhNormal { net: self.net.frozen(), dim: self.dim, min_std: self.min_std }
    }

    fn stats(&self, s: &Tensor) -> Result<(Tensor, Tensor)> {
        let out = self.net.forward(s)?;
        let mean = out.narrow(D::Minus1, 0, self.dim)?;
        let std = (softplus(&out.narrow(D::Minus1, self.dim, self.dim)?)? + self.min_std)?;
        Ok((mean, std))
    }

    /// A reparameterised sample: gradients reach the policy through the action.
    pub fn sample(&self, s: &Tensor, noise: &mut Noise) -> Result<Sample> {
        let (mean, std) = self.stats(s)?;
        let eps = noise.normal(mean.shape(), mean.device())?;
        let u = (&mean + (&std * &eps)?)?;
        let gauss = (((eps.sqr()? * -0.5)? - std.log()?)? - 0.5 * (2.0 * std::f64::consts::PI).ln())?;
        let dims = (&gauss - log_tanh_jacobian(&u)?)?;
        let action = u.tanh()?;
        Ok(Sample { action, log_prob: dims.sum(D::Minus1)?, log_prob_dims: Some(dims), entropy: None })
    }

    /// The deterministic action tanh(mean), for evaluation.
    pub fn mode(&self, s: &Tensor) -> Result<Tensor> {
        self.stats(s)?.0.tanh()
    }

    /// log pi(a_i | s) per dimension (B, A) of given actions in (-1, 1), with the tanh
    /// correction; gradients reach both the policy and `a`. Actions are clipped to
    /// 1 - 1e-6 in magnitude before atanh.
    pub fn log_prob_dims(&self, s: &Tensor, a: &Tensor) -> Result<Tensor> {
        let (mean, std) = self.stats(s)?;
        let u = atanh(a, 1e-6)?;
        let jacobian = log_tanh_jacobian(&u)?;
        crate::nn::dist::gaussian_log_prob_dims(&u, &mean, &std)? - jacobian
    }
}

/// pi(a | s) = (1 - u) softmax(logits(s)) + u / n, actions as one-hot vectors. The uniform
/// share u (`actor_critic.unimix`, DreamerV3's 1%) keeps every action's probability at u / n
/// or more, so a policy that has settled on one action still samples the others and
/// REINFORCE still gets their advantages.
pub struct OneHotCategorical {
    net: Mlp,
    n: usize,
    unimix: f64,
    /// Straight-through gradients: the one-hot sample carries the gradient of the
    /// probabilities (one_hot + p - stopgrad(p)).
    pub straight_through: bool,
}

/// log((1 - u) softmax(logits) + u / n) over the last dimension.
fn mixed_log_probs(logits: &Tensor, unimix: f64) -> Result<Tensor> {
    let logp = log_softmax(logits)?;
    if unimix == 0.0 {
        return Ok(logp);
    }
    let n = logits.dim(D::Minus1)? as f64;
    ((logp.exp()? * (1.0 - unimix))? + unimix / n)?.log()
}

impl OneHotCategorical {
    pub fn new(
        vb: VarBuilder,
        input: usize,
        hidden: &[usize],
        n: usize,
        unimix: f64,
        straight_through: bool,
    ) -> Result<Self> {
        Ok(OneHotCategorical { net: Mlp::new(vb, input, hidden, n, Act::Elu)?, n, unimix, straight_through })
    }

    /// Sample by inverting the CDF at a seeded uniform draw per row.
    pub fn sample(&self, s: &Tensor, noise: &mut Noise) -> Result<Sample> {
        let logp = mixed_log_probs(&self.net.forward(s)?, self.unimix)?;
        let probs = logp.exp()?;
        let hard = inverse_cdf(&probs, &noise.uniform(&(probs.dim(0)?, 1).into(), s.device())?)?;
        let log_prob = (&hard * &logp)?.sum(D::Minus1)?;
        let entropy = (&probs * &logp)?.sum(D::Minus1)?.neg()?;
        let action = if self.straight_through { (&hard + (&probs - probs.detach())?)? } else { hard };
        Ok(Sample { action, log_prob, log_prob_dims: None, entropy: Some(entropy) })
    }

    /// The most probable action, one-hot, for evaluation.
    pub fn mode(&self, s: &Tensor) -> Result<Tensor> {
        let best = self.net.forward(s)?.argmax(D::Minus1)?;
        one_hot(&best, self.n)
    }
}

/// Rows of indices (B,) u32 as one-hot rows (B, n), where they are.
fn one_hot(idx: &Tensor, n: usize) -> Result<Tensor> {
    let columns = Tensor::arange(0u32, n as u32, idx.device())?.unsqueeze(0)?;
    columns.broadcast_eq(&idx.unsqueeze(1)?)?.to_dtype(DType::F32)
}

/// One-hot rows of k = the first index at which the running sum of a row of `probs` (B, n)
/// exceeds its `u` (B, 1), or the last where rounding leaves none: ops on the device, no
/// read. The running sums are the sequential f32 adds p_0, p_0 + p_1, ...
fn inverse_cdf(probs: &Tensor, u: &Tensor) -> Result<Tensor> {
    let n = probs.dim(D::Minus1)?;
    let mut acc = probs.narrow(D::Minus1, 0, 1)?;
    let mut below = acc.le(u)?.to_dtype(DType::U32)?;
    for k in 1..n {
        acc = (acc + probs.narrow(D::Minus1, k, 1)?)?;
        below = (below + acc.le(u)?.to_dtype(DType::U32)?)?;
    }
    one_hot(&below.minimum((n - 1) as u32)?.squeeze(1)?, n)
}

/// The actor of either kind of action space.
pub enum Actor {
    Continuous(TanhNormal),
    Discrete(OneHotCategorical),
}

impl Actor {
    /// A tanh-Normal over a box, or a one-hot categorical over `n` discrete actions.
    pub fn new(vb: VarBuilder, input: usize, cfg: &ActorCriticConfig, action: &ActionSpace) -> Result<Self> {
        Ok(match action {
            ActionSpace::Discrete(n) => {
                Actor::Discrete(OneHotCategorical::new(vb, input, &cfg.hidden, *n, cfg.unimix, cfg.straight_through)?)
            }
            ActionSpace::Box { low, .. } => {
                Actor::Continuous(TanhNormal::new(vb, input, &cfg.hidden, low.len(), cfg.min_std)?)
            }
        })
    }

    pub fn sample(&self, s: &Tensor, noise: &mut Noise) -> Result<Sample> {
        match self {
            Actor::Continuous(p) => p.sample(s, noise),
            Actor::Discrete(p) => p.sample(s, noise),
        }
    }

    pub fn mode(&self, s: &Tensor) -> Result<Tensor> {
        match self {
            Actor::Continuous(p) => p.mode(s),
            Actor::Discrete(p) => p.mode(s),
        }
    }

    /// Whether the actor learns by backpropagation through the dynamics (tanh-Normal, or
    /// straight-through categorical) rather than by REINFORCE.
    pub fn through_dynamics(&self) -> bool {
        match self {
            Actor::Continuous(_) => true,
            Actor::Discrete(p) => p.straight_through,
        }
    }

    /// The action to collect with: Gaussian noise of std `amount` on the mode, clipped to
    /// [-1, 1] (continuous, Dreamer v1), or a policy sample replaced by a uniformly random
    /// action with probability `amount` (discrete).
    pub fn explore(&self, s: &Tensor, amount: f64, noise: &mut Noise) -> Result<Tensor> {
        match self {
            Actor::Continuous(p) => {
                let mode = p.mode(s)?;
                (&mode + (noise.normal(mode.shape(), mode.device())? * amount)?)?.clamp(-1.0, 1.0)
            }
            Actor::Discrete(p) => {
                let sample = p.sample(s, noise)?.action.detach().to_vec2::<f32>()?;
                let rows: Vec<f32> = sample
                    .into_iter()
                    .flat_map(|row| {
                        use rand::Rng;
                        if noise.rng.random::<f64>() < amount {
                            let mut r = vec![0f32; p.n];
                            r[noise.rng.random_range(0..p.n)] = 1.0;
                            r
                        } else {
                            row
                        }
                    })
                    .collect();
                Tensor::from_vec(rows, (s.dim(0)?, p.n), s.device())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inverse_cdf_picks_the_first_running_sum_above_u_as_a_host_loop_does() {
        let mut noise = Noise::new(11);
        for n in [2, 3, 6] {
            let probs = log_softmax(&noise.normal(&(3000, n).into(), &Device::Cpu).unwrap()).unwrap().exp().unwrap();
            let u = noise.uniform(&(3000, 1).into(), &Device::Cpu).unwrap();
            let got = inverse_cdf(&probs, &u).unwrap().argmax(1).unwrap().to_vec1::<u32>().unwrap();
            let (p, u) = (probs.to_vec2::<f32>().unwrap(), u.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            for (r, (row, &ur)) in p.iter().zip(&u).enumerate() {
                let mut acc = 0f32;
                let k = row.iter().position(|&q| {
                    acc += q;
                    ur < acc
                });
                assert_eq!(got[r] as usize, k.unwrap_or(n - 1), "n = {n}, row {r}: {row:?}, u = {ur}");
            }
        }
        // u past the last running sum (rounding) takes the last action.
        let edge = inverse_cdf(
            &Tensor::new(&[[0.5f32, 0.25]], &Device::Cpu).unwrap(),
            &Tensor::new(&[[0.9f32]], &Device::Cpu).unwrap(),
        );
        assert_eq!(edge.unwrap().to_vec2::<f32>().unwrap(), vec![vec![0.0, 1.0]]);
    }
    use crate::nn::params::Params;
    use candle_core::Device;

    #[test]
    fn tanh_normal_scores_given_actions_as_it_scores_its_own_samples() {
        let params = Params::new(0);
        let pi = TanhNormal::new(params.builder(&Device::Cpu), 5, &[16], 3, 0.1).unwrap();
        let mut noise = Noise::new(2);
        let s = noise.normal(&(64, 5).into(), &Device::Cpu).unwrap();
        let sample = pi.sample(&s, &mut noise).unwrap();
        let drawn = sample.log_prob_dims.unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let scored = pi.log_prob_dims(&s, &sample.action).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let actions = sample.action.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        // Near |a| = 1, f32 atanh loses the digits tanh rounded away; compare elsewhere.
        let inside: Vec<usize> = (0..actions.len()).filter(|&i| actions[i].abs() < 0.99).collect();
        assert!(inside.len() > actions.len() / 2);
        for i in inside {
            let (a, b) = (drawn[i], scored[i]);
            assert!((a - b).abs() < 1e-3 * (1.0 + a.abs()), "{a} vs {b} at action {}", actions[i]);
        }
    }

    #[test]
    fn tanh_normal_actions_are_valid_and_its_losses_have_finite_gradients() {
        let params = Params::new(0);
        let pi = TanhNormal::new(params.builder(&Device::Cpu), 5, &[16], 3, 0.1).unwrap();
        let mut noise = Noise::new(1);
        let s = noise.normal(&(64, 5).into(), &Device::Cpu).unwrap();
        let sample = pi.sample(&s, &mut noise).unwrap();
        let a = sample.action.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(a.iter().all(|v| v.abs() <= 1.0) && a.len() == 192);
        // A backprop-through-dynamics style loss: maximise a function of the action, minus entropy.
        let loss = ((sample.action.sum_all().unwrap().neg().unwrap()) + sample.log_prob.mean_all().unwrap()).unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in params.vars() {
            let g = grads.get(&var).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(g.is_finite() && g > 0.0, "{name}: {g}");
        }
        // The per-dimension log-probs add up to the joint one.
        let joint = sample.log_prob_dims.unwrap().sum(D::Minus1).unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(joint, sample.log_prob.to_vec1::<f32>().unwrap());
    }

    #[test]
    fn tanh_correction_matches_the_change_of_variables() {
        // 1-d: log p(a) = log N(u) - log(1 - tanh(u)^2) with a = tanh(u).
        let u = Tensor::new(&[-3.0f32, -0.5, 0.0, 1.2, 4.0], &Device::Cpu).unwrap();
        let got = log_tanh_jacobian(&u).unwrap().to_vec1::<f32>().unwrap();
        for (i, &x) in [-3.0f32, -0.5, 0.0, 1.2, 4.0].iter().enumerate() {
            assert!((got[i] - (1.0 - x.tanh().powi(2)).ln()).abs() < 1e-4, "{x}: {}", got[i]);
        }
    }

    #[test]
    fn categorical_samples_are_one_hot_follow_the_probabilities_and_reinforce_has_gradients() {
        let params = Params::new(2);
        let pi = OneHotCategorical::new(params.builder(&Device::Cpu), 4, &[16], 2, 0.0, false).unwrap();
        let mut noise = Noise::new(3);
        let s = Tensor::zeros((4000, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let sample = pi.sample(&s, &mut noise).unwrap();
        let a = sample.action.to_vec2::<f32>().unwrap();
        assert!(a.iter().all(|r| r.iter().sum::<f32>() == 1.0 && r.iter().all(|&v| v == 0.0 || v == 1.0)));
        let p0 = sample.log_prob.exp().unwrap().to_vec1::<f32>().unwrap();
        let freq = a.iter().filter(|r| r[0] == 1.0).count() as f32 / 4000.0;
        let prob_first = if a[0][0] == 1.0 { p0[0] } else { 1.0 - p0[0] };
        assert!((freq - prob_first).abs() < 0.03, "frequency {freq}, probability {prob_first}");
        // REINFORCE with a baseline and an entropy bonus.
        let advantage = noise.normal(&(4000,).into(), &Device::Cpu).unwrap();
        let loss = ((&sample.log_prob * &advantage).unwrap().mean_all().unwrap().neg().unwrap()
            - (sample.entropy.unwrap().mean_all().unwrap() * 1e-3).unwrap())
        .unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in params.vars() {
            let g = grads.get(&var).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(g.is_finite(), "{name}: {g}");
        }
        let st = OneHotCategorical { straight_through: true, ..pi };
        let sample = st.sample(&s.narrow(0, 0, 8).unwrap(), &mut noise).unwrap();
        let g = sample.action.sum(0).unwrap().narrow(0, 0, 1).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(params.vars().iter().any(|(_, v)| g.get(v).is_some()), "straight-through passes gradients");
    }

    #[test]
    fn the_uniform_share_bounds_every_probability_below() {
        let logits = Tensor::new(&[[60f32, -60.0, 0.0], [1.0, 2.0, 3.0]], &Device::Cpu).unwrap();
        let mixed = mixed_log_probs(&logits, 0.03).unwrap().exp().unwrap().to_vec2::<f32>().unwrap();
        let plain = log_softmax(&logits).unwrap().exp().unwrap().to_vec2::<f32>().unwrap();
        for (m, p) in mixed.iter().flatten().zip(plain.iter().flatten()) {
            assert!((m - (0.97 * p + 0.01)).abs() < 1e-6, "{m} vs {p}");
        }
        assert!(mixed[0][1] >= 0.01 - 1e-7 && (mixed[0].iter().sum::<f32>() - 1.0).abs() < 1e-6, "{mixed:?}");
        assert_eq!(
            mixed_log_probs(&logits, 0.0).unwrap().to_vec2::<f32>().unwrap(),
            log_softmax(&logits).unwrap().to_vec2::<f32>().unwrap()
        );
    }
}
