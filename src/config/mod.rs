//! Run configuration: TOML presets with inheritance, typed `--set` overrides, and errors
//! that name the key.
//!
//! A preset may name a `base` preset (a path relative to itself); its tables are merged
//! key by key under the preset's own. `--set a.b=value` overrides one key; the value is
//! read as TOML (`3`, `0.5`, `true`, `[1, 2]`), or else taken as a string. Every key must
//! exist in [`Config`]: an unknown key is an error that suggests the nearest known one.
//! The free-form table `env.options` holds the task's own options and is checked by the
//! task itself (`envs_py`).

mod docs;
mod table;

use crate::keys::{documented, Ranged};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use table::{apply_by_task, apply_set, check_keys, key_holding, merge, read_preset, BY_TASK};

use serde::{Deserialize, Serialize};
use toml::{Table, Value};

use crate::agent::actor_critic::PixelAgent;
use crate::agent::config::{ActorCriticConfig, SacConfig};
use crate::cip::config::{CausalConfig, CipConfig};
use crate::device::DeviceSpec;
use crate::env::{EnvOptions, OptionValue};
use crate::error::{Error, Result};
use crate::world_model::config::{Block, WorldModelConfig};

documented! {
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct EnvConfig {
        /// Task name, e.g. `cartpole_factors`, `dmc/cheetah_run`.
        pub task: String [Any],
        /// Copies run in worker processes.
        pub num_envs: usize [AtLeast(1.0)],
        /// The task's options (`envs_py.make(task, **options)`), e.g. distractor = "video".
        pub options: BTreeMap<String, Value> [Any],
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig { task: "cartpole_factors".into(), num_envs: 1, options: BTreeMap::new() }
    }
}

documented! {
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct TrainConfig {
        /// Env steps (counting action repeat) of the whole run.
        pub env_steps: usize [AtLeast(1.0)],
        /// Env steps of random actions before the first update.
        pub prefill: usize [Any],
        /// World-model updates alone, before the first burst (DreamerV1's `pretrain`): the
        /// actor learns nothing from a model that does not yet know the dynamics.
        pub pretrain: usize [Any],
        /// Env steps between two bursts of updates.
        pub update_every: usize [AtLeast(1.0)],
        /// Updates per burst (state mode: per `update_every` env steps).
        pub updates: usize [AtLeast(1.0)],
        /// Sequences per batch (state mode: transitions per batch).
        pub batch: usize [AtLeast(1.0)],
        /// Steps per sequence of a pixel batch.
        pub length: usize [AtLeast(2.0)],
        /// Frames the replay holds at most.
        pub replay_capacity: usize [AtLeast(1.0)],
        /// State mode: env steps between two metrics rows (pixel mode writes one per burst).
        pub log_every: usize [AtLeast(1.0)],
        /// Env steps between checkpoints.
        pub checkpoint_every: usize [AtLeast(1.0)],
        /// Checkpoints kept, the newest; each can be resumed from, its replay included.
        pub keep_checkpoints: usize [AtLeast(1.0)],
        /// Env faults a run survives: each (an exception in the simulator, or a NaN or
        /// infinity it returned) ends its episode and rebuilds the env; one more stops the run.
        pub max_env_faults: usize [Any],
        /// Where the networks run: `cpu`, `cuda` (the first GPU) or `cuda:N`.
        pub device: DeviceSpec [Any],
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            env_steps: 1_000_000,
            prefill: 5000,
            pretrain: 0,
            update_every: 1000,
            updates: 100,
            batch: 50,
            length: 50,
            replay_capacity: 1_000_000,
            log_every: 1000,
            checkpoint_every: 50_000,
            keep_checkpoints: 3,
            max_env_faults: 100,
            device: DeviceSpec::Cpu,
        }
    }
}

documented! {
    /// Evaluation on env copies of their own, with the actor's mode (no exploration).
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct EvalConfig {
        /// Env steps between evaluations (0: only at the end).
        pub every: usize [Any],
        /// Episodes per evaluation.
        pub episodes: usize [AtLeast(1.0)],
        /// Also evaluate a uniformly random policy once at the start, for comparison.
        pub random_baseline: bool [Any],
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig { every: 10_000, episodes: 10, random_baseline: true }
    }
}

documented! {
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields, default)]
    pub struct Config {
        /// Preset name, used in the default run directory name.
        pub name: String [Any],
        /// The seed every random stream of the run derives from.
        pub seed: u64 [Any],
        /// What `cip train` runs: world_model, dreamer, ifactor, cip, sac or cip_sac.
        pub agent: Agent [Any],
        /// The task and its options.
        pub env: EnvConfig [Table],
        /// Schedule, batches, replay and checkpoints.
        pub train: TrainConfig [Table],
        /// Evaluation during and after training.
        pub eval: EvalConfig [Table],
        /// The world model of the pixel agents.
        pub world_model: WorldModelConfig [Table],
        /// The pixel agents' actor-critic in imagination.
        pub actor_critic: ActorCriticConfig [Table],
        /// The CIP layer of `cip` and `cip_sac`.
        pub cip: CipConfig [Table],
        /// SAC of the state-vector agents.
        pub sac: SacConfig [Table],
        /// Causal discovery of `cip_sac`.
        pub causal: CausalConfig [Table],
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            name: "run".into(),
            seed: 0,
            agent: Agent::Cip,
            env: EnvConfig::default(),
            train: TrainConfig::default(),
            eval: EvalConfig::default(),
            world_model: WorldModelConfig::default(),
            actor_critic: ActorCriticConfig::default(),
            cip: CipConfig::default(),
            sac: SacConfig::default(),
            causal: CausalConfig::default(),
        }
    }
}

/// What `cip train` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Agent {
    /// The world model alone, on random actions (the data of `cip probe`).
    WorldModel,
    /// A one-block RSSM with an actor-critic in imagination (Dreamer v1).
    Dreamer,
    /// The four-block world model; the actor and value read s^r.
    Ifactor,
    /// IFactor with CIP's counterfactual swaps and causal action empowerment.
    Cip,
    /// SAC on state vectors.
    Sac,
    /// SAC with CIP's causal discovery, weights, swaps and empowerment (Algorithm 1).
    CipSac,
}

/// A choice: any of its values.
impl crate::keys::InRange for Agent {}

impl Agent {
    /// Whether the agent learns from state vectors (else from pixels).
    pub fn is_state(self) -> bool {
        matches!(self, Agent::Sac | Agent::CipSac)
    }

    /// The pixel agent that acts, if this is one.
    pub fn pixel(self) -> Option<PixelAgent> {
        match self {
            Agent::Dreamer => Some(PixelAgent::Dreamer),
            Agent::Ifactor => Some(PixelAgent::Ifactor),
            Agent::Cip => Some(PixelAgent::Cip),
            Agent::WorldModel | Agent::Sac | Agent::CipSac => None,
        }
    }

    /// The name a config writes.
    pub fn name(self) -> &'static str {
        match self {
            Agent::WorldModel => "world_model",
            Agent::Dreamer => "dreamer",
            Agent::Ifactor => "ifactor",
            Agent::Cip => "cip",
            Agent::Sac => "sac",
            Agent::CipSac => "cip_sac",
        }
    }
}

/// Keys removed from the config, as (table, key, the value the code still follows): a run
/// directory that holds one with that value resumes ([`Config::from_saved_run`]).
const RETIRED: &[(&str, &str, Value)] = &[("cip", "causal_weights", Value::Boolean(true))];

const TASK_FAMILIES: &[&str] = &["dmc/", "dmc_state/", "gym/", "metaworld/", "metaworld_sparse/", "adroit/"];

impl Config {
    /// The preset at `path` with its bases and the `--set` overrides, checked and validated.
    /// The preset's `by_task` tables whose task prefix `env.task` starts with are merged
    /// under the preset, the longest prefix last, before the `--set` overrides.
    pub fn load(path: &Path, sets: &[String]) -> Result<Config> {
        let mut table = read_preset(path, 0)?;
        let by_task = table.remove(BY_TASK);
        let set_all = |table: &mut Table| -> Result<()> {
            sets.iter().try_for_each(|s| apply_set(table, s).map_err(docs::with_key_doc))
        };
        if let Some(by_task) = by_task {
            let mut probe = table.clone();
            set_all(&mut probe)?;
            let task = probe.get("env").and_then(|e| e.get("task")).and_then(Value::as_str).map(str::to_string);
            let task = task.unwrap_or_else(|| EnvConfig::default().task);
            apply_by_task(&mut table, by_task, &task).map_err(docs::with_key_doc)?;
        }
        set_all(&mut table)?;
        Self::from_table(table)
    }

    pub fn from_table(table: Table) -> Result<Config> {
        Self::checked(table).map_err(docs::with_key_doc)
    }

    /// The config a run directory saved (its config.toml, every key written out). A key
    /// removed since then is dropped where it holds the one value the code still follows,
    /// so that the run resumes as it was; any other value of it is an error naming the key.
    pub fn from_saved_run(mut table: Table) -> Result<Config> {
        for (section, key, kept) in RETIRED {
            let Some(Value::Table(t)) = table.get_mut(*section) else { continue };
            match t.remove(*key) {
                Some(v) if v != *kept => {
                    let why = format!("was removed; this run holds {v}, and cip now always runs with {kept}");
                    return Err(Error::config(format!("{section}.{key}"), why));
                }
                _ => {}
            }
        }
        Self::from_table(table)
    }

    /// `cfg` as a TOML preset with every key's doc and default as comments (`cip config`).
    pub fn describe(&self) -> Result<String> {
        docs::describe(self)
    }

    fn checked(table: Table) -> Result<Config> {
        let reference = Table::try_from(Config::default()).map_err(|e| Error::Msg(format!("default config: {e}")))?;
        check_keys(&table, &reference, "")?;
        let mut full = reference;
        merge(&mut full, table.clone());
        let cfg: Config = Value::Table(full).try_into().map_err(|e: toml::de::Error| {
            let message = e.message().to_string();
            // A value type that checks itself names its key ("train.device: ...").
            if let Some((key, rest)) = message.split_once(": ").filter(|(k, _)| docs::key_doc(k).is_some()) {
                return Error::config(key, rest);
            }
            // serde names a bad enum value but not its key: find the user's key that holds it.
            let bad = message.strip_prefix("unknown variant `").and_then(|m| m.split('`').next());
            Error::config(bad.and_then(|v| key_holding(&table, "", v)).unwrap_or_else(|| "config".into()), message)
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The resolved config as TOML, as written to the run directory.
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string(self).map_err(|e| Error::Msg(format!("cannot write the config: {e}")))
    }

    /// The task options as the bridge takes them.
    pub fn env_options(&self) -> Result<EnvOptions> {
        self.env
            .options
            .iter()
            .map(|(k, v)| {
                let value = match v {
                    Value::Boolean(b) => OptionValue::Bool(*b),
                    Value::Integer(i) => OptionValue::Int(*i),
                    Value::Float(f) => OptionValue::Float(*f),
                    Value::String(s) => OptionValue::Str(s.clone()),
                    other => {
                        return Err(Error::config(
                            format!("env.options.{k}"),
                            format!("must be a bool, number or string, got {other}"),
                        ))
                    }
                };
                Ok((k.clone(), value))
            })
            .collect()
    }

    /// What one key's range cannot say: the replay holds at least one batch (of sequences in
    /// pixel mode), and state mode's random steps fill one before the first update, so that a
    /// run cannot finish having trained nothing.
    fn check_sizes(&self) -> Result<()> {
        let t = &self.train;
        let (need, what) = match self.agent.is_state() {
            true => (t.batch, format!("train.batch = {}", t.batch)),
            false => (t.batch * t.length, format!("train.batch x train.length = {} x {}", t.batch, t.length)),
        };
        if t.replay_capacity < need {
            return Err(Error::config(
                "train.replay_capacity",
                format!("must hold at least one batch ({what}), got {}", t.replay_capacity),
            ));
        }
        if self.agent.is_state() && t.prefill < t.batch {
            return Err(Error::config(
                "train.prefill",
                format!(
                    "must be at least train.batch = {} (random steps fill the first batch), got {}",
                    t.batch, t.prefill
                ),
            ));
        }
        Ok(())
    }

    /// Every key's range ([`crate::keys::Range`]), then what ranges cannot say; each error
    /// names its key.
    pub fn validate(&self) -> Result<()> {
        let named = |(key, message)| Error::Config { key, message };
        self.check_ranges("").map_err(named)?;
        self.check_sizes()?;
        let task = &self.env.task;
        if task != "cartpole_factors" && !TASK_FAMILIES.iter().any(|f| task.starts_with(f) && task.len() > f.len()) {
            return Err(Error::config(
                "env.task",
                format!(
                    "unknown task {task:?}; tasks are cartpole_factors or {} (see `cip envs`)",
                    TASK_FAMILIES.iter().map(|f| format!("{f}...")).collect::<Vec<_>>().join(", ")
                ),
            ));
        }
        if let Some(Value::String(dir)) = self.env.options.get("videos") {
            if dir != "default" && dir != "test" && !PathBuf::from(dir).is_dir() {
                return Err(Error::config("env.options.videos", format!("video directory {dir:?} does not exist")));
            }
        }
        if self.agent == Agent::Dreamer {
            if let Some(b) = Block::ALL[1..].iter().find(|&&b| self.world_model.blocks.get(b).on()) {
                return Err(Error::config(
                    format!("world_model.blocks.{}", b.name()),
                    "the dreamer agent has one latent block (ar); switch the others off with deter = 0, stoch = 0 (configs/dreamer_*.toml do)",
                ));
            }
        }
        self.world_model.validate().map_err(named)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str, sets: &[&str]) -> Result<Config> {
        let mut table: Table = toml::from_str(text).unwrap();
        for s in sets {
            apply_set(&mut table, s).map_err(docs::with_key_doc)?;
        }
        Config::from_table(table)
    }

    fn key_of(r: Result<Config>) -> String {
        match r {
            Err(Error::Config { key, message }) => format!("{key}: {message}"),
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn sets_are_typed_and_nested() {
        let cfg = load(
            "[train]\nbatch = 4",
            &[
                "train.length=8",
                "world_model.lambda_a=0.5",
                "env.options.distractor=video",
                "world_model.head_hidden=[16, 16]",
                "world_model.kl.nn.beta=4",
            ],
        )
        .unwrap();
        assert_eq!((cfg.train.batch, cfg.train.length), (4, 8));
        assert_eq!((cfg.world_model.kl.nn.beta, cfg.world_model.kl.ar.beta), (4.0, 1.0));
        assert_eq!(cfg.world_model.lambda_a, 0.5);
        assert_eq!(cfg.world_model.head_hidden, vec![16, 16]);
        assert_eq!(cfg.env_options().unwrap()["distractor"], OptionValue::Str("video".into()));
    }

    #[test]
    fn unknown_keys_suggest_the_nearest() {
        let e = key_of(load("[train]\nbatchsize = 4", &[]));
        assert!(e.starts_with("train.batchsize: unknown key; did you mean `train.batch`?"), "{e}");
        let e = key_of(load("", &["world_model.blocks.ar.detter=3"]));
        assert!(e.contains("world_model.blocks.ar.detter") && e.contains("`world_model.blocks.ar.deter`"), "{e}");
        // Options that were tried and dropped are gone (docs/design.md, "What was tried").
        let e = key_of(load("", &["world_model.lambda_nn_sr=1"]));
        assert!(e.starts_with("world_model.lambda_nn_sr: unknown key"), "{e}");
        let e = key_of(load("agent = \"cip_sac\"", &["cip.causal_weights=false"]));
        assert!(e.starts_with("cip.causal_weights: unknown key"), "{e}");
        let saved = |v: bool| {
            let mut table = Table::try_from(Config::default()).unwrap();
            table["cip"].as_table_mut().unwrap().insert("causal_weights".into(), Value::Boolean(v));
            Config::from_saved_run(table)
        };
        saved(true).expect("a run saved with the retired key at its kept value resumes");
        let e = key_of(saved(false));
        assert!(e.starts_with("cip.causal_weights: was removed; this run holds false"), "{e}");
        let e = key_of(load("sed = 3", &[]));
        assert!(e.contains("did you mean `seed`"), "{e}");
    }

    #[test]
    fn bad_values_name_the_key() {
        for (sets, key) in [
            (vec!["train.batch=0"], "train.batch"),
            (vec!["train.length=1"], "train.length"),
            (vec!["env.num_envs=0"], "env.num_envs"),
            (vec!["env.task=dmc_pixels/cheetah"], "env.task"),
            (vec!["env.options.videos=/no/such/dir"], "env.options.videos"),
            (vec!["world_model.blocks.nr.deter=0"], "world_model.blocks.nr"),
            (vec!["world_model.kl.nn.beta=-1.0"], "world_model.kl.nn"),
            (vec!["agent=alphazero"], "agent"),
            (vec!["cip.empowerment_estimate=model"], "cip.empowerment_estimate: unknown variant `model`"),
            (vec!["cip.augment_into=batch"], "cip.augment_into"),
            (vec!["cip.empowerment_estimate=r3"], "cip.empowerment_estimate: unknown variant `r3`"),
        ] {
            let sets: Vec<&str> = sets;
            let e = key_of(load("", &sets));
            assert!(e.starts_with(key), "{sets:?}: {e}");
        }
        load("agent = \"cip\"", &["cip.empowerment_estimate=entropies"]).expect("pixel mode's Eq. 5");
        let e = key_of(load("", &["train.batch=-3"]));
        assert!(e.starts_with("train.batch: must be >= 0"), "{e}");
        let e = key_of(load("", &["world_model.lambda_r=high"]));
        assert!(e.starts_with("world_model.lambda_r: expected float"), "{e}");
    }

    #[test]
    fn every_shipped_preset_loads() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut dirs = vec![root];
        let mut loaded = 0;
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    dirs.push(path);
                } else if path.extension().is_some_and(|e| e == "toml") {
                    Config::load(&path, &[]).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
                    loaded += 1;
                }
            }
        }
        assert!(loaded >= 12, "only {loaded} presets found");
    }

    #[test]
    fn by_task_overrides_apply_by_prefix_and_sets_win() {
        let state = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/state");
        let load = |preset: &str, sets: &[&str]| {
            let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
            Config::load(&state.join(preset), &sets).unwrap()
        };
        let reach = load("paper.toml", &["env.task=metaworld/reach"]);
        assert_eq!((reach.train.batch, reach.sac.hidden.clone()), (512, vec![1024, 1024]));
        let sparse = load("paper.toml", &["env.task=metaworld_sparse/push"]);
        assert_eq!(sparse.train.batch, 512, "the prefix metaworld covers metaworld_sparse/");
        let cheetah = load("paper.toml", &["env.task=gym/HalfCheetah-v5"]);
        assert_eq!((cheetah.train.batch, cheetah.sac.hidden.clone()), (256, vec![256, 256]));
        let dmc = load("paper.toml", &[]);
        assert_eq!(
            (dmc.env.task.as_str(), dmc.train.batch, dmc.sac.hidden.clone()),
            ("dmc_state/cheetah_run", 512, vec![1024, 1024])
        );
        let dmc_cpu = load("cpu.toml", &[]);
        assert_eq!(
            (dmc_cpu.train.batch, dmc_cpu.sac.hidden.clone()),
            (256, vec![256, 256]),
            "cpu.toml's by_task wins over its base's"
        );
        let cpu = load("cpu.toml", &["env.task=metaworld/reach"]);
        assert_eq!((cpu.train.env_steps, cpu.train.batch, cpu.sac.hidden.clone()), (300_000, 256, vec![256, 256]));
        let set = load("cpu.toml", &["env.task=metaworld/reach", "train.batch=64"]);
        assert_eq!(set.train.batch, 64, "--set wins over by_task");
        let mut table: Table = toml::from_str("[by_task.metaworld]\ntrain = { bach = 3 }").unwrap();
        let e = apply_by_task(&mut table.clone(), table.remove("by_task").unwrap(), "dmc_state/cheetah_run");
        let e = key_of(e.map(|_| Config::default()));
        assert!(e.starts_with("by_task.metaworld: train.bach: unknown key"), "{e}");
    }

    #[test]
    fn presets_inherit_from_their_base() {
        let dir = std::env::temp_dir().join(format!("cip-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("base.toml"), "seed = 7\n[train]\nbatch = 9\nlength = 10\n").unwrap();
        std::fs::write(dir.join("child.toml"), "base = \"base.toml\"\n[train]\nlength = 20\n").unwrap();
        let cfg = Config::load(&dir.join("child.toml"), &["seed=8".into()]).unwrap();
        assert_eq!((cfg.seed, cfg.train.batch, cfg.train.length), (8, 9, 20));
        let back = Config::from_table(toml::from_str(&cfg.to_toml().unwrap()).unwrap()).unwrap();
        assert_eq!(back, cfg);
        std::fs::remove_dir_all(dir).ok();
    }
}
