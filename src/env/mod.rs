//! Environments as seen from Rust: a trait over tensors, single and vectorised.
//!
//! The only implementation is the pyo3 bridge to `envs_py` in [`python`]; nothing else in
//! the crate touches Python. Observations are `u8` tensors of shape (H, W, C) for pixel
//! tasks and `f32` vectors for state tasks; a vector env stacks them on a leading axis.
//! Actions are `f32` tensors: the action vector for box spaces, a one-hot vector (or any
//! scores, whose argmax is taken) for discrete ones.

pub mod preview;
pub mod python;
pub mod python_thread;
pub mod venv;

use std::collections::BTreeMap;

use candle_core::Tensor;

use crate::error::Result;

/// Ground-truth variables of one step, `info["factors"]`: group name to values.
pub type Factors = BTreeMap<String, Vec<f32>>;

#[derive(Debug, Clone, PartialEq)]
pub enum ActionSpace {
    Discrete(usize),
    Box { low: Vec<f32>, high: Vec<f32> },
}

impl ActionSpace {
    /// Length of the action tensor: the box dimension, or the number of discrete actions.
    pub fn dim(&self) -> usize {
        match self {
            ActionSpace::Discrete(n) => *n,
            ActionSpace::Box { low, .. } => low.len(),
        }
    }

    pub fn is_discrete(&self) -> bool {
        matches!(self, ActionSpace::Discrete(_))
    }

    /// Box actions (n, A) in [-1, 1] (a tanh policy's range) mapped affinely onto
    /// [low, high]; unchanged where the box is [-1, 1] already, and for discrete spaces.
    pub fn from_unit(&self, a: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            ActionSpace::Box { low, high } if low.iter().chain(high).any(|&v| v.abs() != 1.0) => {
                let lo = Tensor::new(low.as_slice(), a.device())?;
                let half = Tensor::new(
                    high.iter().zip(low).map(|(h, l)| (h - l) / 2.0).collect::<Vec<f32>>().as_slice(),
                    a.device(),
                )?;
                (a + 1.0)?.broadcast_mul(&half)?.broadcast_add(&lo)
            }
            _ => Ok(a.clone()),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObsDtype {
    U8,
    F32,
}

/// What a task looks like from outside.
#[derive(Debug, Clone)]
pub struct EnvSpec {
    pub task: String,
    pub obs_shape: Vec<usize>,
    pub obs_dtype: ObsDtype,
    pub action: ActionSpace,
    /// Agent steps per episode before truncation, where the task has a limit.
    pub steps_per_episode: Option<usize>,
    /// Env steps per agent step (schedules count env steps, action repeat included).
    pub action_repeat: usize,
    /// Names of the state observation's dimensions and of the action's, where the task gives
    /// them (joints and actuators of the MuJoCo tasks); the causal plots label rows with them.
    pub obs_names: Option<Vec<String>>,
    pub action_names: Option<Vec<String>>,
}

impl EnvSpec {
    /// The name of state dimension `i` (`s<i>` where the task gives none).
    pub fn obs_name(&self, i: usize) -> String {
        self.obs_names.as_ref().and_then(|n| n.get(i).cloned()).unwrap_or_else(|| format!("s{i}"))
    }

    /// The name of action dimension `i` (`a<i>` where the task gives none).
    pub fn action_name(&self, i: usize) -> String {
        self.action_names.as_ref().and_then(|n| n.get(i).cloned()).unwrap_or_else(|| format!("a{i}"))
    }

    pub fn is_pixels(&self) -> bool {
        self.obs_dtype == ObsDtype::U8 && self.obs_shape.len() == 3
    }
}

/// One transition of a single environment.
#[derive(Debug)]
pub struct Step {
    pub obs: Tensor,
    pub reward: f32,
    pub terminated: bool,
    pub truncated: bool,
    pub factors: Factors,
}

impl Step {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

pub trait Env {
    fn spec(&self) -> &EnvSpec;
    fn reset(&mut self, seed: Option<u64>) -> Result<(Tensor, Factors)>;
    fn step(&mut self, action: &Tensor) -> Result<Step>;
}

/// One transition of every copy of a vector env. Episodes reset by themselves: where copy i
/// ended, `obs` row i is the first observation of its next episode and `final_obs[i]` the
/// last of the episode that ended.
#[derive(Debug)]
pub struct VecStep {
    pub obs: Tensor,
    pub reward: Vec<f32>,
    pub terminated: Vec<bool>,
    pub truncated: Vec<bool>,
    pub factors: Vec<Factors>,
    pub final_obs: Vec<Option<Tensor>>,
    pub final_factors: Vec<Option<Factors>>,
    /// Where copy i's env raised inside `step`, or returned a NaN or infinity, and was
    /// rebuilt: the message (task, worker, seed, step, traceback or what was not finite).
    /// That step counts as truncated, with the last finite observation and a reward of 0.
    pub errors: Vec<Option<String>>,
    /// `info["success"]` of copy i's step, where the task reports one (Meta-World).
    pub success: Vec<Option<bool>>,
}

/// n copies of a task. `step_async` hands the actions to the workers and returns at once,
/// so the caller can compute while they run; `step_wait` collects the results.
pub trait VecEnv {
    fn spec(&self) -> &EnvSpec;
    fn num_envs(&self) -> usize;
    /// Copy i is seeded with `seed + i`.
    fn reset(&mut self, seed: Option<u64>) -> Result<(Tensor, Vec<Factors>)>;
    fn step_async(&mut self, actions: &Tensor) -> Result<()>;
    fn step_wait(&mut self) -> Result<VecStep>;
    fn step(&mut self, actions: &Tensor) -> Result<VecStep> {
        self.step_async(actions)?;
        self.step_wait()
    }
}

/// Options passed to `envs_py.make` as keyword arguments.
pub type EnvOptions = BTreeMap<String, OptionValue>;

/// A typed option value, as written in a config or `--set key=value`.
#[derive(Debug, Clone, PartialEq)]
pub enum OptionValue {
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
}

impl OptionValue {
    /// Parse a command-line value: `true`/`false`, an integer, a float, or else a string.
    pub fn parse(text: &str) -> Self {
        let t = text.trim();
        match t {
            "true" => return OptionValue::Bool(true),
            "false" => return OptionValue::Bool(false),
            _ => {}
        }
        if let Ok(i) = t.parse::<i64>() {
            return OptionValue::Int(i);
        }
        if let Ok(f) = t.parse::<f64>() {
            return OptionValue::Float(f);
        }
        OptionValue::Str(t.trim_matches('"').to_string())
    }
}

/// A uniformly random action as the tensor the envs take: a box sample, or a one-hot vector.
pub fn random_action(space: &ActionSpace, rng: &mut impl rand::Rng) -> Vec<f32> {
    match space {
        ActionSpace::Discrete(n) => {
            let mut one_hot = vec![0.0; *n];
            one_hot[rng.random_range(0..*n)] = 1.0;
            one_hot
        }
        ActionSpace::Box { low, high } => low.iter().zip(high).map(|(&l, &h)| rng.random_range(l..=h)).collect(),
    }
}

/// The actions of `n` env copies, rows of `dim`, as the bridge reads them: on the host.
pub fn host_actions(rows: Vec<f32>, n: usize, dim: usize) -> Result<Tensor> {
    Ok(Tensor::from_vec(rows, (n, dim), &candle_core::Device::Cpu)?)
}

/// A uniformly random action for each of `n` env copies (see [`random_action`]).
pub fn random_actions(space: &ActionSpace, n: usize, rng: &mut impl rand::Rng) -> Result<Tensor> {
    host_actions((0..n).flat_map(|_| random_action(space, rng)).collect(), n, space.dim())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn option_values_are_typed() {
        assert_eq!(OptionValue::parse("true"), OptionValue::Bool(true));
        assert_eq!(OptionValue::parse("2"), OptionValue::Int(2));
        assert_eq!(OptionValue::parse("0.5"), OptionValue::Float(0.5));
        assert_eq!(OptionValue::parse("video"), OptionValue::Str("video".into()));
        assert_eq!(OptionValue::parse("\"2\""), OptionValue::Str("2".into()));
    }
}
