//! The four-block recurrent state-space model.
//!
//! Each active block b has a GRU state h_b and a diagonal Gaussian state z_b with
//! std = softplus(.) + min_std. Transitions (the prior p(z_b,t | h_b,t), h_b,t = GRU(x, h_b,t-1)):
//!
//! | block | reads z of t-1 | reads a_t-1 |
//! |---|---|---|
//! | ar | ar, nr | yes |
//! | nr | ar, nr | no |
//! | an | ar, nr, an, nn | yes |
//! | nn | ar, nr, an, nn | no |
//!
//! so the reward-relevant part s^r = (ar, nr) is a closed latent MDP. The posterior
//! q(z_t | h_t, e_t) is one MLP over all h and the frame embedding e_t, split per block.
//!
//! The parameters are per block. A step ([`Transition`]) runs them block by block on the
//! CPU, where FLOPs set the speed, and all at once elsewhere ([`Fused`]), where kernel
//! launches set the speed of small recurrent steps: there the blocks' layers are assembled
//! into block-structured matrices whose off-table blocks are constant zeros, so one GRU runs
//! over the concatenated h and one head gives every prior, about 25 ops a step instead of
//! about 80. The zeros are not parameters: they get no gradient and stay zero.

use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

use super::config::{Block, WorldModelConfig, REWARD_RELEVANT};
use crate::nn::dense::dense;
use crate::nn::noise::Noise;
use crate::nn::{frozen_linear, softplus, Act, GruCell};

/// The blocks whose z block `b`'s transition reads, and whether it reads the action (the
/// table above).
fn reads(b: Block) -> (&'static [Block], bool) {
    match b {
        Block::Ar => (REWARD_RELEVANT, true),
        Block::Nr => (REWARD_RELEVANT, false),
        Block::An => (&Block::ALL, true),
        Block::Nn => (&Block::ALL, false),
    }
}

/// A diagonal Gaussian over one block's z.
#[derive(Debug, Clone)]
pub struct Dist {
    pub mean: Tensor,
    pub std: Tensor,
}

impl Dist {
    /// KL(self || other), summed over the last dimension.
    pub fn kl(&self, other: &Dist) -> Result<Tensor> {
        let var_ratio = (&self.std / &other.std)?.sqr()?;
        let mahalanobis = ((&self.mean - &other.mean)? / &other.std)?.sqr()?;
        (((var_ratio + mahalanobis)? - 1.0)? * 0.5 - (&self.std / &other.std)?.log()?)?.sum(D::Minus1)
    }

    /// The KL loss of a block over steps t, balanced (DreamerV2 Eq. 2) and with free nats
    /// per sample: `a mean max(KL(sg(q_t) || p_t), f) + (1 - a) mean max(KL(q_t || sg(p_t)), f)`.
    /// Returns (mean KL, the loss).
    pub fn balanced_kl(posteriors: &[&Dist], priors: &[&Dist], a: f64, free_nats: f64) -> Result<(Tensor, Tensor)> {
        let per_step = |f: &dyn Fn(&Dist, &Dist) -> Result<Tensor>| -> Result<Tensor> {
            Tensor::stack(&posteriors.iter().zip(priors).map(|(q, p)| f(q, p)).collect::<Result<Vec<_>>>()?, 0)
        };
        let dynamics = per_step(&|q, p| q.detach().kl(p))?;
        let representation = per_step(&|q, p| q.kl(&p.detach()))?;
        let loss = ((dynamics.maximum(free_nats)?.mean_all()? * a)?
            + (representation.maximum(free_nats)?.mean_all()? * (1.0 - a))?)?;
        Ok((dynamics.mean_all()?.detach(), loss))
    }

    pub fn detach(&self) -> Dist {
        Dist { mean: self.mean.detach(), std: self.std.detach() }
    }

    /// The rows of several, stacked in order.
    pub fn cat(dists: &[&Dist]) -> Result<Dist> {
        let join = |pick: &dyn Fn(&Dist) -> &Tensor| Tensor::cat(&dists.iter().map(|d| pick(d)).collect::<Vec<_>>(), 0);
        Ok(Dist { mean: join(&|d| &d.mean)?, std: join(&|d| &d.std)? })
    }
}

/// The latent state: h and z of every active block, in [`Rssm::active`] order.
#[derive(Debug, Clone)]
pub struct State {
    pub h: Vec<Tensor>,
    pub z: Vec<Tensor>,
}

impl State {
    /// The rows of several states stacked, in order: (sum of rows, .) per block.
    pub fn cat(states: &[State]) -> Result<State> {
        let blocks = states[0].h.len();
        let join = |pick: &dyn Fn(&State) -> &Tensor| Tensor::cat(&states.iter().map(pick).collect::<Vec<_>>(), 0);
        Ok(State {
            h: (0..blocks).map(|j| join(&|s: &State| &s.h[j])).collect::<Result<_>>()?,
            z: (0..blocks).map(|j| join(&|s: &State| &s.z[j])).collect::<Result<_>>()?,
        })
    }

    pub fn detach(&self) -> State {
        State { h: self.h.iter().map(Tensor::detach).collect(), z: self.z.iter().map(Tensor::detach).collect() }
    }
}

/// One block's transition parameters: x = ELU(input [z reads, a]), h = GRU(x, h), and the
/// prior head p(z | h).
struct BlockTransition {
    /// Slots (into [`Rssm::active`]) of the z it reads at t-1, and whether it reads a_t-1.
    reads: Vec<usize>,
    takes_action: bool,
    input: Linear,
    gru: GruCell,
    prior_hidden: Linear,
    prior_out: Linear,
}

impl BlockTransition {
    fn frozen(&self) -> BlockTransition {
        BlockTransition {
            reads: self.reads.clone(),
            takes_action: self.takes_action,
            input: frozen_linear(&self.input),
            gru: self.gru.frozen(),
            prior_hidden: frozen_linear(&self.prior_hidden),
            prior_out: frozen_linear(&self.prior_out),
        }
    }

    /// h_t = GRU(x(z_t-1, a_t-1), h_t-1) of block slot `j` and its prior p(z_t | h_t).
    fn step(&self, j: usize, prev: &State, prev_action: &Tensor, stoch: usize, min_std: f64) -> Result<(Tensor, Dist)> {
        let mut inputs: Vec<&Tensor> = self.reads.iter().map(|&k| &prev.z[k]).collect();
        if self.takes_action {
            inputs.push(prev_action);
        }
        let layer = |l: &Linear, x: &Tensor, act| dense(x, l.weight(), l.bias(), act);
        let x = layer(&self.input, &Tensor::cat(&inputs, D::Minus1)?, Some(Act::Elu))?;
        let h = self.gru.step(&x, &prev.h[j])?;
        let raw = layer(&self.prior_out, &layer(&self.prior_hidden, &h, Some(Act::Elu))?, None)?;
        let std = (softplus(&raw.narrow(D::Minus1, stoch, stoch)?)? + min_std)?;
        Ok((h, Dist { mean: raw.narrow(D::Minus1, 0, stoch)?, std }))
    }
}

/// One step of every block's transition, as a rollout runs it (see the module docs).
pub enum Transition<'a> {
    /// Block by block, each through its own layers: the fewest FLOPs.
    Blocks(&'a Rssm),
    /// All blocks in one pass: the fewest ops.
    Fused(Fused),
}

/// Every block's transition as one step: the blocks' layers assembled into block-structured
/// matrices (built once per rollout by [`Rssm::fused`], while the weights are fixed).
pub struct Fused {
    /// (n hidden, sum z + A): block j's rows see the z it reads and, for ar and an, a_t-1.
    input: Linear,
    /// Over [x of every block, h of every block]: r rows of all blocks, then u rows.
    gru: GruCell,
    /// Block-diagonal, h_j -> block j's hidden units.
    prior_hidden: Linear,
    /// Block-diagonal; every block's mean rows, then every block's std rows.
    prior_out: Linear,
    deter: Vec<usize>,
    stoch: Vec<usize>,
    min_std: f64,
}

pub struct Rssm {
    /// The blocks that are on, in [`Block::ALL`] order.
    pub active: Vec<Block>,
    transitions: Vec<BlockTransition>,
    posterior_hidden: Linear,
    posterior_out: Linear,
    deter: Vec<usize>,
    stoch: Vec<usize>,
    action_dim: usize,
    min_std: f64,
}

impl Rssm {
    pub fn new(vb: VarBuilder, cfg: &WorldModelConfig, embed_dim: usize, action_dim: usize) -> Result<Self> {
        let active: Vec<Block> = Block::ALL.into_iter().filter(|&b| cfg.blocks.get(b).on()).collect();
        let deter: Vec<usize> = active.iter().map(|&b| cfg.blocks.get(b).deter).collect();
        let stoch: Vec<usize> = active.iter().map(|&b| cfg.blocks.get(b).stoch).collect();
        let mut transitions = Vec::new();
        for (j, &b) in active.iter().enumerate() {
            let (blocks, takes_action) = reads(b);
            let reads: Vec<usize> = (0..active.len()).filter(|&k| blocks.contains(&active[k])).collect();
            let input = reads.iter().map(|&k| stoch[k]).sum::<usize>() + if takes_action { action_dim } else { 0 };
            let vb = vb.pp(b.name());
            transitions.push(BlockTransition {
                reads,
                takes_action,
                input: candle_nn::linear(input, cfg.hidden, vb.pp("input"))?,
                gru: GruCell::new(vb.pp("gru"), cfg.hidden, deter[j])?,
                prior_hidden: candle_nn::linear(deter[j], cfg.hidden, vb.pp("prior_hidden"))?,
                prior_out: candle_nn::linear(cfg.hidden, 2 * stoch[j], vb.pp("prior_out"))?,
            });
        }
        let posterior_hidden =
            candle_nn::linear(deter.iter().sum::<usize>() + embed_dim, cfg.hidden, vb.pp("posterior_hidden"))?;
        let posterior_out = candle_nn::linear(cfg.hidden, 2 * stoch.iter().sum::<usize>(), vb.pp("posterior_out"))?;
        Ok(Rssm {
            active,
            transitions,
            posterior_hidden,
            posterior_out,
            deter,
            stoch,
            action_dim,
            min_std: cfg.min_std,
        })
    }

    /// The same model with detached weights, for the actor's step through imagined
    /// dynamics: gradients reach the states and actions, never the world model's weights.
    pub fn frozen(&self) -> Rssm {
        Rssm {
            active: self.active.clone(),
            transitions: self.transitions.iter().map(BlockTransition::frozen).collect(),
            posterior_hidden: frozen_linear(&self.posterior_hidden),
            posterior_out: frozen_linear(&self.posterior_out),
            deter: self.deter.clone(),
            stoch: self.stoch.clone(),
            action_dim: self.action_dim,
            min_std: self.min_std,
        }
    }

    /// Position of block `b` among the active ones.
    pub fn slot(&self, b: Block) -> Option<usize> {
        self.active.iter().position(|&a| a == b)
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Width of the feature [h, z] of the given blocks (inactive ones count 0).
    pub fn feature_dim(&self, blocks: &[Block]) -> usize {
        blocks.iter().filter_map(|&b| self.slot(b)).map(|j| self.deter[j] + self.stoch[j]).sum()
    }

    /// Width of z of the given blocks.
    pub fn stoch_dim(&self, blocks: &[Block]) -> usize {
        blocks.iter().filter_map(|&b| self.slot(b)).map(|j| self.stoch[j]).sum()
    }

    pub fn initial(&self, batch: usize, device: &candle_core::Device) -> Result<State> {
        let zeros = |n| Tensor::zeros((batch, n), candle_core::DType::F32, device);
        Ok(State {
            h: self.deter.iter().map(|&d| zeros(d)).collect::<Result<_>>()?,
            z: self.stoch.iter().map(|&s| zeros(s)).collect::<Result<_>>()?,
        })
    }

    /// [h, z] of the given blocks, concatenated (None if none of them is on).
    pub fn feature(&self, state: &State, blocks: &[Block]) -> Result<Option<Tensor>> {
        let parts: Vec<&Tensor> =
            blocks.iter().filter_map(|&b| self.slot(b)).flat_map(|j| [&state.h[j], &state.z[j]]).collect();
        if parts.is_empty() {
            return Ok(None);
        }
        Tensor::cat(&parts, D::Minus1).map(Some)
    }

    /// [h, z] of s^r = (ar, nr). ar is always on, so this is never empty.
    pub fn feature_sr(&self, state: &State) -> Result<Tensor> {
        self.feature_with_ar(state, REWARD_RELEVANT)
    }

    /// [h, z] of every block that is on.
    pub fn feature_all(&self, state: &State) -> Result<Tensor> {
        self.feature_with_ar(state, &Block::ALL)
    }

    /// [h, z] of ar alone.
    pub fn feature_ar(&self, state: &State) -> Result<Tensor> {
        self.feature_with_ar(state, &[Block::Ar])
    }

    /// [`Rssm::feature`] of blocks that include ar, which the config never switches off.
    fn feature_with_ar(&self, state: &State, blocks: &[Block]) -> Result<Tensor> {
        debug_assert!(blocks.contains(&Block::Ar) && self.active[0] == Block::Ar);
        Ok(self.feature(state, blocks)?.expect("ar is always on"))
    }

    /// z of the given blocks, concatenated (None if none of them is on).
    pub fn stoch_of(&self, state: &State, blocks: &[Block]) -> Result<Option<Tensor>> {
        let parts: Vec<&Tensor> = blocks.iter().filter_map(|&b| self.slot(b)).map(|j| &state.z[j]).collect();
        if parts.is_empty() {
            return Ok(None);
        }
        Tensor::cat(&parts, D::Minus1).map(Some)
    }

    /// The deterministic step and the priors: h_t = GRU(x(z_t-1, a_t-1), h_t-1), p(z_t | h_t).
    /// (A rollout builds its [`Transition`] once and steps it.)
    pub fn prior(&self, prev: &State, prev_action: &Tensor) -> Result<(Vec<Tensor>, Vec<Dist>)> {
        self.transition()?.prior(prev, prev_action)
    }

    /// The step for the device the weights are on: block by block on the CPU, fused elsewhere.
    pub fn transition(&self) -> Result<Transition<'_>> {
        Ok(match self.posterior_out.weight().device().is_cpu() {
            true => Transition::Blocks(self),
            false => Transition::Fused(self.fused()?),
        })
    }

    /// The posterior's hidden layer, ELU(Linear([h_t of every block, e_t])).
    fn posterior_layer(&self, h: &[Tensor], embed: &Tensor) -> Result<Tensor> {
        let mut inputs: Vec<&Tensor> = h.iter().collect();
        inputs.push(embed);
        self.posterior_hidden.forward(&Tensor::cat(&inputs, D::Minus1)?)?.elu(1.0)
    }

    /// q(z_t | h_t, e_t) for every block.
    pub fn posterior(&self, h: &[Tensor], embed: &Tensor) -> Result<Vec<Dist>> {
        let hidden = self.posterior_layer(h, embed)?;
        split_dists(&self.posterior_out.forward(&hidden)?, &self.stoch, self.min_std)
    }

    /// Every block's transition as one fused step, from the current weights.
    pub fn fused(&self) -> Result<Fused> {
        let (n, device) = (self.active.len(), self.posterior_out.weight().device());
        let hidden = vec![self.transitions[0].input.weight().dim(0)?; n];
        let cols_in: Vec<usize> = self.stoch.iter().copied().chain([self.action_dim]).collect();
        let input = assemble(&hidden, &cols_in, device, |j, k| {
            let t = &self.transitions[j];
            let w = t.input.weight();
            if k == n {
                return t.takes_action.then(|| w.narrow(1, w.dim(1)? - self.action_dim, self.action_dim)).transpose();
            }
            let Some(at) = t.reads.iter().position(|&r| r == k) else { return Ok(None) };
            let offset = t.reads[..at].iter().map(|&r| self.stoch[r]).sum();
            Ok(Some(w.narrow(1, offset, self.stoch[k])?))
        })?;
        let input_b = Tensor::cat(&self.transitions.iter().map(|t| bias(&t.input)).collect::<Result<Vec<_>>>()?, 0)?;
        let gru = self.fused_gru(&hidden)?;
        let prior_hidden: Vec<&Linear> = self.transitions.iter().map(|t| &t.prior_hidden).collect();
        let prior_hidden = block_diagonal(&prior_hidden, &hidden, &self.deter, device)?;
        // Means of every block, then stds: each block's rows [mean; std] split in two halves.
        let halves: Vec<usize> = self.stoch.iter().chain(&self.stoch).copied().collect();
        let half = |i: usize| (i / n, i % n);
        let out_w = assemble(&halves, &hidden, device, |i, k| {
            let (h, j) = half(i);
            (j == k)
                .then(|| self.transitions[j].prior_out.weight().narrow(0, h * self.stoch[j], self.stoch[j]))
                .transpose()
        })?;
        let out_b = (0..2 * n)
            .map(|i| {
                let (h, j) = half(i);
                bias(&self.transitions[j].prior_out)?.narrow(0, h * self.stoch[j], self.stoch[j])
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Fused {
            input: Linear::new(input, Some(input_b)),
            gru,
            prior_hidden,
            prior_out: Linear::new(out_w, Some(Tensor::cat(&out_b, 0)?)),
            deter: self.deter.clone(),
            stoch: self.stoch.clone(),
            min_std: self.min_std,
        })
    }

    /// The blocks' GRU cells as one cell over [x of every block, h of every block].
    fn fused_gru(&self, hidden: &[usize]) -> Result<GruCell> {
        let (n, device) = (self.active.len(), self.posterior_out.weight().device());
        let cells: Vec<[&Linear; 3]> = self.transitions.iter().map(|t| t.gru.layers()).collect();
        // The gates: r rows of every block, then u rows; block j's gate rows read x_j and h_j.
        let gate_rows: Vec<usize> = self.deter.iter().chain(&self.deter).copied().collect();
        let gate_cols: Vec<usize> = hidden.iter().chain(&self.deter).copied().collect();
        let gates = assemble(&gate_rows, &gate_cols, device, |i, k| {
            let (gate, j) = (i / n, i % n);
            let rows = cells[j][0].weight().narrow(0, gate * self.deter[j], self.deter[j])?;
            Ok(match (k < n, k % n == j) {
                (true, true) => Some(rows.narrow(1, 0, hidden[j])?),
                (false, true) => Some(rows.narrow(1, hidden[j], self.deter[j])?),
                _ => None,
            })
        })?;
        let gates_b = (0..2 * n)
            .map(|i| bias(cells[i % n][0])?.narrow(0, (i / n) * self.deter[i % n], self.deter[i % n]))
            .collect::<Result<Vec<_>>>()?;
        let layers = |which: usize| cells.iter().map(|c| c[which]).collect::<Vec<_>>();
        Ok(GruCell::from_layers(
            Linear::new(gates, Some(Tensor::cat(&gates_b, 0)?)),
            block_diagonal(&layers(1), &self.deter, hidden, device)?,
            block_diagonal(&layers(2), &self.deter, &self.deter, device)?,
        ))
    }
}

impl Transition<'_> {
    /// h_t = GRU(x(z_t-1, a_t-1), h_t-1) and p(z_t | h_t) of every block.
    pub fn prior(&self, prev: &State, prev_action: &Tensor) -> Result<(Vec<Tensor>, Vec<Dist>)> {
        match self {
            Transition::Fused(f) => f.prior(prev, prev_action),
            Transition::Blocks(rssm) => {
                let steps = rssm
                    .transitions
                    .iter()
                    .enumerate()
                    .map(|(j, t)| t.step(j, prev, prev_action, rssm.stoch[j], rssm.min_std));
                Ok(steps.collect::<Result<Vec<_>>>()?.into_iter().unzip())
            }
        }
    }

    /// One imagined step under the priors of all blocks.
    pub fn imagine(&self, prev: &State, action: &Tensor, noise: &mut Noise) -> Result<State> {
        let (h, priors) = self.prior(prev, action)?;
        Ok(State { h, z: sample_all(&priors, noise)? })
    }
}

impl Fused {
    /// h_t = GRU(x(z_t-1, a_t-1), h_t-1) and p(z_t | h_t) of every block, in one pass.
    pub fn prior(&self, prev: &State, prev_action: &Tensor) -> Result<(Vec<Tensor>, Vec<Dist>)> {
        let mut z: Vec<&Tensor> = prev.z.iter().collect();
        z.push(prev_action);
        let x = dense(&Tensor::cat(&z, D::Minus1)?, self.input.weight(), self.input.bias(), Some(Act::Elu))?;
        let h = self.gru.step(&x, &Tensor::cat(&prev.h, D::Minus1)?)?;
        let hidden = dense(&h, self.prior_hidden.weight(), self.prior_hidden.bias(), Some(Act::Elu))?;
        let raw = dense(&hidden, self.prior_out.weight(), self.prior_out.bias(), None)?;
        let mut offset = 0;
        let hs = self
            .deter
            .iter()
            .map(|&d| {
                offset += d;
                h.narrow(D::Minus1, offset - d, d)
            })
            .collect::<Result<_>>()?;
        Ok((hs, split_dists(&raw, &self.stoch, self.min_std)?))
    }
}

/// The bias of a layer built by `candle_nn::linear`, which always has one.
fn bias(l: &Linear) -> Result<Tensor> {
    l.bias().cloned().ok_or_else(|| candle_core::Error::Msg("a transition layer without a bias".into()))
}

/// The matrix whose block (i, k), of `rows[i]` x `cols[k]`, is `part(i, k)`, or constant
/// zeros where that is None (a read the transition table forbids).
fn assemble(
    rows: &[usize],
    cols: &[usize],
    device: &candle_core::Device,
    part: impl Fn(usize, usize) -> Result<Option<Tensor>>,
) -> Result<Tensor> {
    let rows = rows
        .iter()
        .enumerate()
        .map(|(i, &r)| {
            let parts = cols
                .iter()
                .enumerate()
                .map(|(k, &c)| part(i, k)?.map_or_else(|| Tensor::zeros((r, c), candle_core::DType::F32, device), Ok))
                .collect::<Result<Vec<_>>>()?;
            Tensor::cat(&parts, 1)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::cat(&rows, 0)
}

/// One layer from one per block, block-diagonal: block j's outputs (`rows[j]`) read only its
/// inputs (`cols[j]`).
fn block_diagonal(layers: &[&Linear], rows: &[usize], cols: &[usize], device: &candle_core::Device) -> Result<Linear> {
    let w = assemble(rows, cols, device, |j, k| Ok((j == k).then(|| layers[j].weight().clone())))?;
    let b = Tensor::cat(&layers.iter().map(|l| bias(l)).collect::<Result<Vec<_>>>()?, 0)?;
    Ok(Linear::new(w, Some(b)))
}

/// Per-block diagonal Gaussians from raw head outputs laid out as [every mean, every std].
fn split_dists(raw: &Tensor, stoch: &[usize], min_std: f64) -> Result<Vec<Dist>> {
    let total: usize = stoch.iter().sum();
    let mut offset = 0;
    stoch
        .iter()
        .map(|&s| {
            offset += s;
            let mean = raw.narrow(D::Minus1, offset - s, s)?;
            let std_raw = raw.narrow(D::Minus1, total + offset - s, s)?;
            Ok(Dist { mean, std: (softplus(&std_raw)? + min_std)? })
        })
        .collect()
}

/// A reparameterised sample mean + std * eps of each block's z. The noise of every block is
/// drawn block after block, (rows, z_b) each, and moved to the device in one transfer.
pub fn sample_all(dists: &[Dist], noise: &mut Noise) -> Result<Vec<Tensor>> {
    let sizes: Vec<usize> = dists.iter().map(|d| d.mean.elem_count()).collect();
    let eps = noise.normal(&sizes.iter().sum::<usize>().into(), dists[0].mean.device())?;
    let mut offset = 0;
    dists
        .iter()
        .zip(sizes)
        .map(|(d, n)| {
            offset += n;
            &d.mean + (&d.std * eps.narrow(0, offset - n, n)?.reshape(d.mean.shape())?)?
        })
        .collect()
}

/// A posterior rollout over a sequence: per time step, the state and both distributions.
pub struct Rollout {
    pub states: Vec<State>,
    pub posteriors: Vec<Vec<Dist>>,
    pub priors: Vec<Vec<Dist>>,
}

impl Rssm {
    /// Filter a sequence: `embeds[t]` (B, E) and `prev_actions[t]` (B, A), the action that led
    /// to frame t (zeros at t = 0), from the zero state.
    pub fn observe(&self, embeds: &[Tensor], prev_actions: &[Tensor], noise: &mut Noise) -> Result<Rollout> {
        self.observe_with(&self.transition()?, embeds, prev_actions, noise)
    }

    /// [`Rssm::observe`] through the given step.
    pub fn observe_with(
        &self,
        step: &Transition,
        embeds: &[Tensor],
        prev_actions: &[Tensor],
        noise: &mut Noise,
    ) -> Result<Rollout> {
        let batch = embeds[0].dim(0)?;
        let mut state = self.initial(batch, embeds[0].device())?;
        let mut out = Rollout { states: Vec::new(), posteriors: Vec::new(), priors: Vec::new() };
        for (e, a) in embeds.iter().zip(prev_actions) {
            let (h, priors) = step.prior(&state, a)?;
            let posts = self.posterior(&h, e)?;
            let z = sample_all(&posts, noise)?;
            state = State { h, z };
            out.states.push(state.clone());
            out.posteriors.push(posts);
            out.priors.push(priors);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::params::Params;
    use candle_core::Device;

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect()
    }

    fn setup() -> (Rssm, State, Tensor, Noise) {
        setup_with(&WorldModelConfig::default())
    }

    fn setup_with(cfg: &WorldModelConfig) -> (Rssm, State, Tensor, Noise) {
        let rssm = Rssm::new(Params::new(0).builder(&Device::Cpu), cfg, 16, 3).unwrap();
        let mut noise = Noise::new(1);
        let h = rssm.deter.iter().map(|&d| noise.normal(&(2, d).into(), &Device::Cpu).unwrap()).collect();
        let z = rssm.stoch.iter().map(|&s| noise.normal(&(2, s).into(), &Device::Cpu).unwrap()).collect();
        let action = noise.normal(&(2, 3).into(), &Device::Cpu).unwrap();
        (rssm, State { h, z }, action, noise)
    }

    #[test]
    fn balanced_kl_splits_the_plain_kl_gradient_between_prior_and_posterior() {
        let d = &Device::Cpu;
        let var = |v: &[f32]| candle_core::Var::from_slice(v, (1, 2), d).unwrap();
        let (qm, pm) = (var(&[0.3, -0.2]), var(&[-0.4, 0.5]));
        let std = Tensor::new(&[[0.7f32, 1.3]], d).unwrap();
        let q = Dist { mean: qm.as_tensor().clone(), std: std.clone() };
        let p = Dist { mean: pm.as_tensor().clone(), std: (&std * 1.5).unwrap() };
        let grad = |g: &candle_core::backprop::GradStore, x: &candle_core::Var| {
            g.get(x).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap()
        };
        let plain = q.kl(&p).unwrap().sum_all().unwrap();
        let g = plain.backward().unwrap();
        let (gq, gp) = (grad(&g, &qm), grad(&g, &pm));
        let (kl, loss) = Dist::balanced_kl(&[&q], &[&p], 0.8, 0.0).unwrap();
        assert!((kl.to_scalar::<f32>().unwrap() - plain.to_scalar::<f32>().unwrap()).abs() < 1e-6);
        let g = loss.backward().unwrap();
        let (bq, bp) = (grad(&g, &qm), grad(&g, &pm));
        for i in 0..2 {
            assert!(
                (bq[i] - 0.2 * gq[i]).abs() < 1e-6 && (bp[i] - 0.8 * gp[i]).abs() < 1e-5,
                "{bq:?} {bp:?} {gq:?} {gp:?}"
            );
        }
        // Free nats above the KL stop every gradient.
        let (_, loss) = Dist::balanced_kl(&[&q], &[&p], 0.8, 10.0).unwrap();
        assert!(loss.backward().unwrap().get(&qm).is_none_or(|g| g
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            == 0.0));
    }

    /// Both steps: block by block, and fused.
    fn both(rssm: &Rssm) -> [Transition<'_>; 2] {
        [Transition::Blocks(rssm), Transition::Fused(rssm.fused().unwrap())]
    }

    fn prior_means(step: &Transition, state: &State, action: &Tensor) -> Vec<Vec<u32>> {
        step.prior(state, action).unwrap().1.iter().map(|d| [bits(&d.mean), bits(&d.std)].concat()).collect()
    }

    /// Perturb h and z of `blocks` at t-1: the priors of `closed` stay bit-identical, those of
    /// `open` change.
    fn check_reads(cfg: &WorldModelConfig, blocks: [Block; 2], closed: [Block; 2], open: &[Block]) {
        check_reads_of(&setup_with(cfg).0, blocks, closed, open);
    }

    fn check_reads_of(rssm: &Rssm, blocks: [Block; 2], closed: [Block; 2], open: &[Block]) {
        let mut noise = Noise::new(1);
        let state = State {
            h: rssm.deter.iter().map(|&d| noise.normal(&(2, d).into(), &Device::Cpu).unwrap()).collect(),
            z: rssm.stoch.iter().map(|&s| noise.normal(&(2, s).into(), &Device::Cpu).unwrap()).collect(),
        };
        let action = noise.normal(&(2, 3).into(), &Device::Cpu).unwrap();
        let mut perturbed = state.clone();
        for b in blocks {
            let j = rssm.slot(b).unwrap();
            perturbed.z[j] = noise.normal(perturbed.z[j].shape(), &Device::Cpu).unwrap();
            perturbed.h[j] = noise.normal(perturbed.h[j].shape(), &Device::Cpu).unwrap();
        }
        for step in both(rssm) {
            let (before, after) = (prior_means(&step, &state, &action), prior_means(&step, &perturbed, &action));
            for b in closed {
                assert_eq!(before[b as usize], after[b as usize], "prior of {} changed", b.name());
            }
            for &b in open {
                assert_ne!(
                    before[b as usize],
                    after[b as usize],
                    "prior of {} should read the perturbed blocks",
                    b.name()
                );
            }
        }
    }

    #[test]
    fn reward_relevant_priors_never_read_the_irrelevant_blocks() {
        check_reads(
            &WorldModelConfig::default(),
            [Block::An, Block::Nn],
            [Block::Ar, Block::Nr],
            &[Block::An, Block::Nn],
        );
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn the_assembled_step_is_each_blocks_own_transition_with_its_gradients() {
        let params = Params::new(0);
        let rssm = Rssm::new(params.builder(&Device::Cpu), &WorldModelConfig::default(), 16, 3).unwrap();
        let mut noise = Noise::new(1);
        let prev = State {
            h: rssm.deter.iter().map(|&d| noise.normal(&(5, d).into(), &Device::Cpu).unwrap()).collect(),
            z: rssm.stoch.iter().map(|&s| noise.normal(&(5, s).into(), &Device::Cpu).unwrap()).collect(),
        };
        let action = noise.normal(&(5, 3).into(), &Device::Cpu).unwrap();
        let [blocks, fused] = both(&rssm);
        let (hs, priors) = fused.prior(&prev, &action).unwrap();
        let (block_hs, block_priors) = blocks.prior(&prev, &action).unwrap();
        let weights: Vec<(Tensor, Tensor)> = (0..4)
            .map(|j| {
                (
                    noise.normal(&(5, rssm.deter[j]).into(), &Device::Cpu).unwrap(),
                    noise.normal(&(5, rssm.stoch[j]).into(), &Device::Cpu).unwrap(),
                )
            })
            .collect();
        let mut fused_loss = Vec::new();
        let mut block_loss = Vec::new();
        for j in 0..4 {
            let (h, d) = (block_hs[j].clone(), block_priors[j].clone());
            assert!(max_diff(&h, &hs[j]) < 1e-5 && max_diff(&d.mean, &priors[j].mean) < 1e-5, "block {j}");
            assert!(max_diff(&d.std, &priors[j].std) < 1e-5, "block {j}");
            let (wh, wz) = &weights[j];
            let loss = |h: &Tensor, d: &Dist| {
                ((h * wh).unwrap().sum_all().unwrap() + ((&d.mean + &d.std).unwrap() * wz).unwrap().sum_all().unwrap())
                    .unwrap()
            };
            fused_loss.push(loss(&hs[j], &priors[j]));
            block_loss.push(loss(&h, &d));
        }
        let sum = |l: Vec<Tensor>| Tensor::stack(&l, 0).unwrap().sum_all().unwrap().backward().unwrap();
        let (fused, blocks) = (sum(fused_loss), sum(block_loss));
        let mut checked = 0;
        for (name, var) in params.vars().into_iter().filter(|(n, _)| !n.starts_with("posterior")) {
            let (f, b) = (fused.get(var.as_tensor()).unwrap(), blocks.get(var.as_tensor()).unwrap());
            checked += 1;
            let scale = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap().max(1e-3);
            assert!(max_diff(f, b) / scale < 1e-4, "{name}: {} of {scale}", max_diff(f, b));
        }
        assert_eq!(checked, 4 * 6 * 2, "weight and bias of every block's input, three GRU and two prior layers");
    }

    #[test]
    fn off_table_entries_stay_exactly_zero_and_the_structure_holds_after_training() {
        let params = Params::new(0);
        let cfg = WorldModelConfig::default();
        let rssm = Rssm::new(params.builder(&Device::Cpu), &cfg, 16, 3).unwrap();
        let mut opt = crate::nn::optim::Adam::new(params.vars(), Default::default()).unwrap();
        let mut noise = Noise::new(2);
        // Steps of Adam on the KL of a short posterior rollout through the fused step.
        for _ in 0..30 {
            let step = rssm.fused().unwrap();
            let mut state = rssm.initial(6, &Device::Cpu).unwrap();
            let mut kl = Vec::new();
            for _ in 0..4 {
                let action = noise.normal(&(6, 3).into(), &Device::Cpu).unwrap();
                let (h, priors) = step.prior(&state, &action).unwrap();
                let posts = rssm.posterior(&h, &noise.normal(&(6, 16).into(), &Device::Cpu).unwrap()).unwrap();
                kl.extend(posts.iter().zip(&priors).map(|(q, p)| q.kl(p).unwrap().mean_all().unwrap()));
                state = State { h, z: sample_all(&posts, &mut noise).unwrap() };
            }
            opt.step(&Tensor::stack(&kl, 0).unwrap().sum_all().unwrap().backward().unwrap()).unwrap();
        }
        // ar's input rows: the z of an and nn are zeros (columns after ar and nr).
        let t = rssm.fused().unwrap();
        let w = t.input.weight();
        let (hidden, sr) = (cfg.hidden, rssm.stoch[0] + rssm.stoch[1]);
        let forbidden = w.narrow(0, 0, 2 * hidden).unwrap().narrow(1, sr, rssm.stoch[2] + rssm.stoch[3]).unwrap();
        assert_eq!(forbidden.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0);
        // nr and nn rows never see the action (the last columns).
        for j in [1, 3] {
            let rows = w.narrow(0, j * hidden, hidden).unwrap().narrow(1, w.dim(1).unwrap() - 3, 3).unwrap();
            assert_eq!(rows.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap(), 0.0, "block {j}");
        }
        check_reads_of(&rssm, [Block::An, Block::Nn], [Block::Ar, Block::Nr], &[Block::An, Block::Nn]);
    }

    #[test]
    fn the_action_enters_only_ar_and_an() {
        let (rssm, state, action, mut noise) = setup();
        let other = noise.normal(action.shape(), &Device::Cpu).unwrap();
        for step in both(&rssm) {
            let (before, after) = (prior_means(&step, &state, &action), prior_means(&step, &state, &other));
            for b in [Block::Nr, Block::Nn] {
                assert_eq!(before[b as usize], after[b as usize], "prior of {} read the action", b.name());
            }
            for b in [Block::Ar, Block::An] {
                assert_ne!(before[b as usize], after[b as usize], "prior of {} ignores the action", b.name());
            }
        }
    }

    #[test]
    fn a_switched_off_block_is_absent_and_dreamer_has_one_block() {
        let cfg = WorldModelConfig::dreamer(200, 30);
        let rssm = Rssm::new(Params::new(0).builder(&Device::Cpu), &cfg, 16, 2).unwrap();
        assert_eq!(rssm.active, vec![Block::Ar]);
        assert_eq!(rssm.feature_dim(&Block::ALL), 230);
        let mut noise = Noise::new(0);
        let embeds = vec![Tensor::zeros((3, 16), candle_core::DType::F32, &Device::Cpu).unwrap(); 4];
        let actions = vec![Tensor::zeros((3, 2), candle_core::DType::F32, &Device::Cpu).unwrap(); 4];
        let out = rssm.observe(&embeds, &actions, &mut noise).unwrap();
        assert_eq!(out.states.len(), 4);
        assert_eq!(out.states[3].z[0].dims(), &[3, 30]);
    }

    #[test]
    fn kl_of_gaussians_matches_the_closed_form() {
        let t = |v: &[f32]| Tensor::new(v, &Device::Cpu).unwrap();
        let q = Dist { mean: t(&[0.5, -1.0]), std: t(&[1.0, 0.5]) };
        let p = Dist { mean: t(&[0.0, 0.0]), std: t(&[2.0, 1.0]) };
        let kl: f32 = q.kl(&p).unwrap().to_scalar().unwrap();
        let closed =
            |mq: f32, sq: f32, mp: f32, sp: f32| (sp / sq).ln() + (sq * sq + (mq - mp).powi(2)) / (2.0 * sp * sp) - 0.5;
        assert!((kl - (closed(0.5, 1.0, 0.0, 2.0) + closed(-1.0, 0.5, 0.0, 1.0))).abs() < 1e-6);
        assert_eq!(q.kl(&q).unwrap().to_scalar::<f32>().unwrap(), 0.0);
    }
}
