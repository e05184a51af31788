//! `cip probe --run DIR`: collect posterior latents on fresh random-action
//! episodes, regress every ground-truth factor group on every block ([h, z], z alone as
//! `<block>.z`, and random ReLU features of [h, z] as `<block>.rf`; with `--encoder`, the
//! encoder's embedding of the current frame as `encoder`; with `--lags K`, linear filters
//! over the last K steps as `<block>.lagK` and `encoder.lagK`), and write the held-out R^2 table (text, `probe.json`, `plots/probe.png`) and `plots/probe_recon.png`: real
//! frames beside the full reconstruction and each block's; and where the decoder draws each
//! block from ([`crate::probe::reliance`]: `decoder_reliance` in `probe.json`,
//! `plots/probe_reliance.png`).

pub mod regression;
pub mod reliance;

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::Tensor;
use image::RgbImage;
use rand::SeedableRng;
use serde_json::json;

use crate::config::Config;
use crate::env::python::PyEnv;
use crate::env::{host_actions, random_action, Env, EnvSpec};
use crate::error::{Error, Result};
use crate::nn::noise::Noise;
use crate::probe::regression::{lagged, r2_table, random_projection, random_relu_features, R2Table};
use crate::probe::reliance::decoder_reliance;
use crate::train::checkpoint;
use crate::train::plots::{self, Labels};
use crate::train::run_dir::run_config;
use crate::world_model::learner::WorldModelLearner;
use crate::world_model::model::{Observed, WorldModel};
use crate::world_model::rssm::State;

/// The world model of a run, with the weights of its latest checkpoint.
pub fn load_world_model(run: &Path, cfg: &Config, action_dim: usize, discrete: bool) -> Result<WorldModelLearner> {
    let learner = WorldModelLearner::new(&cfg.world_model, action_dim, discrete, cfg.seed, &cfg.train.device.open()?)?;
    let dir = checkpoint::latest(run)?;
    crate::nn::store::restore(&learner.params, &checkpoint::read(&dir, "world_model")?, &dir)?;
    Ok(learner)
}

/// One episode: frames (L, H, W, C), the actions that led to them (L, A), and the factors.
struct Episode {
    frames: Vec<u8>,
    prev_actions: Vec<f32>,
    factors: Vec<BTreeMap<String, Vec<f32>>>,
}

/// Fresh episodes until there are at least `episodes` of them and `steps` steps in all.
fn collect(env: &mut PyEnv, episodes: usize, steps: usize, max_steps: usize, seed: u64) -> Result<Vec<Episode>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let a_dim = env.spec().action.dim();
    let (mut eps, mut total) = (Vec::new(), 0);
    while eps.len() < episodes || total < steps {
        let (obs, f) = env.reset(Some(seed + eps.len() as u64))?;
        let mut ep =
            Episode { frames: obs.flatten_all()?.to_vec1::<u8>()?, prev_actions: vec![0.0; a_dim], factors: vec![f] };
        for _ in 0..max_steps {
            let a = random_action(&env.spec().action, &mut rng);
            let step = env.step(&host_actions(a.clone(), 1, a_dim)?.squeeze(0)?)?;
            ep.frames.extend(step.obs.flatten_all()?.to_vec1::<u8>()?);
            ep.prev_actions.extend(&a);
            let done = step.done();
            ep.factors.push(step.factors);
            if done {
                break;
            }
        }
        total += ep.factors.len();
        eps.push(ep);
    }
    Ok(eps)
}

/// `encoder` adds the row `encoder`: the encoder's embedding of each frame, the only way the
/// current frame reaches a posterior (its state carries what earlier frames showed). `lags`
/// above 1 adds linear filters over that many steps: `<block>.lagK` of each block's z, and
/// with `encoder`, `encoder.lagK` of a 256-column random projection of the embedding
/// (`encoder.proj` is that projection alone).
pub fn probe(
    run: &Path,
    episodes: usize,
    steps: usize,
    max_steps: usize,
    encoder: bool,
    lags: usize,
) -> Result<R2Table> {
    let cfg = run_config(run)?;
    let mut env = PyEnv::new(&cfg.env.task, &cfg.env_options()?)?;
    let spec = env.spec().clone();
    let learner = load_world_model(run, &cfg, spec.action.dim(), spec.action.is_discrete())?;
    let model = &learner.model;
    println!("collecting at least {episodes} fresh episodes and {steps} steps of {}", spec.task);
    let eps = collect(&mut env, episodes, steps, max_steps, 1_000_003)?;
    let mut seen = Read::default();
    let mut noise = Noise::new(17);
    for (k, ep) in eps.iter().enumerate() {
        seen.add(model, &spec, ep, k < eps.len() * 7 / 10, encoder, &mut noise)?;
    }
    if seen.is_train.iter().all(|&t| t) || !seen.is_train.iter().any(|&t| t) {
        return Err(Error::Msg("probe: need at least 2 episodes (a train and a held-out part)".into()));
    }
    seen.add_derived_rows(model, lags);
    let table = r2_table(&seen.features, &seen.factors, &seen.episode, &seen.is_train);
    print_table(&table);
    write_report(run, model, &spec.task, &seen, eps.len(), &table)?;
    Ok(table)
}

/// What the probe reads off held-out episodes: each row's features (by row name) and
/// factors (by group), its episode, and whether it fits the regressions; plus the frames of
/// the reconstruction figure and the states of the decoder-reliance maps.
#[derive(Default)]
struct Read {
    features: BTreeMap<String, Vec<Vec<f64>>>,
    factors: BTreeMap<String, Vec<Vec<f64>>>,
    episode: Vec<usize>,
    is_train: Vec<bool>,
    recon_rows: Option<(Vec<Vec<RgbImage>>, Labels)>,
    swap_states: Vec<State>,
    swap_rows: usize,
}

impl Read {
    /// Filter one episode and keep its rows.
    fn add(
        &mut self,
        model: &WorldModel,
        spec: &EnvSpec,
        ep: &Episode,
        train: bool,
        encoder: bool,
        noise: &mut Noise,
    ) -> Result<()> {
        let len = ep.factors.len();
        let shape: Vec<usize> = [1, len].iter().chain(&spec.obs_shape).copied().collect();
        let obs = Tensor::from_vec(ep.frames.clone(), shape, model.device())?;
        let actions = Tensor::from_vec(ep.prev_actions.clone(), (1, len, spec.action.dim()), model.device())?;
        let Observed { frames, embeds, rollout, .. } = model.observe(&obs, &actions, noise)?;
        // Two feature sets per block: [h, z] (what the block's state holds) and z alone (what
        // its own stochastic part adds; the h of an and nn reads every block's z).
        for (j, &b) in model.rssm.active.iter().enumerate() {
            for (state, post) in rollout.states.iter().zip(&rollout.posteriors) {
                let h = state.h[j].flatten_all()?.to_vec1::<f32>()?;
                let m: Vec<f64> = post[j].mean.flatten_all()?.to_vec1::<f32>()?.iter().map(|&v| v as f64).collect();
                let hz = h.iter().map(|&v| v as f64).chain(m.iter().copied()).collect();
                self.features.entry(b.name().to_string()).or_default().push(hz);
                self.features.entry(format!("{}.z", b.name())).or_default().push(m);
            }
        }
        if encoder {
            for e in embeds {
                let row = e.flatten_all()?.to_vec1::<f32>()?.iter().map(|&v| v as f64).collect();
                self.features.entry("encoder".to_string()).or_default().push(row);
            }
        }
        for f in &ep.factors {
            for (g, v) in f {
                self.factors.entry(g.clone()).or_default().push(v.iter().map(|&v| v as f64).collect());
            }
        }
        if self.swap_rows < RELIANCE_ROWS {
            self.swap_states.push(State::cat(&rollout.states)?);
            self.swap_rows += len;
        }
        self.episode.extend(std::iter::repeat_n(self.episode.last().map_or(0, |&e| e + 1), len));
        self.is_train.extend(std::iter::repeat_n(train, len));
        if self.recon_rows.is_none() && len >= 8 {
            self.recon_rows = Some(recon_rows(model, &frames, &rollout.states, len)?);
        }
        Ok(())
    }

    /// The rows computed from others: `<block>.rf`, a ridge on random ReLU features of [h, z]
    /// (what the block holds in a form no linear map reads); with `lags` > 1, linear filters
    /// over the last `lags` steps, `<block>.lagK` of each block's z and, with the encoder
    /// row, `encoder.lagK` of a projection of the embedding (`encoder.proj` is that
    /// projection alone).
    fn add_derived_rows(&mut self, model: &WorldModel, lags: usize) {
        for (j, &b) in model.rssm.active.iter().enumerate() {
            let rf = random_relu_features(&self.features[b.name()], &self.is_train, RANDOM_FEATURES, j as u64);
            self.features.insert(format!("{}.rf", b.name()), rf);
        }
        if lags <= 1 {
            return;
        }
        for &b in &model.rssm.active {
            let rows = lagged(&self.features[&format!("{}.z", b.name())], &self.episode, lags);
            self.features.insert(format!("{}.lag{lags}", b.name()), rows);
        }
        if let Some(embeds) = self.features.get("encoder") {
            let proj = random_projection(embeds, PROJECTED_EMBEDDING, 0);
            self.features.insert(format!("encoder.lag{lags}"), lagged(&proj, &self.episode, lags));
            self.features.insert("encoder.proj".to_string(), proj);
        }
    }
}

/// Eight frames of an episode: the frames, the reconstruction, then each block's decoder.
fn recon_rows(
    model: &WorldModel,
    frames: &Tensor,
    states: &[State],
    len: usize,
) -> Result<(Vec<Vec<RgbImage>>, Labels)> {
    let pick: Vec<u32> = (0..8).map(|i| (i * (len - 1) / 7) as u32).collect();
    let labels = Labels { rows: model.panel_names(), cols: pick.iter().map(|t| format!("t = {t}")).collect() };
    let idx = Tensor::new(pick.as_slice(), frames.device())?;
    let mut rows = vec![
        plots::to_images(&frames.index_select(&idx, 0)?)?,
        plots::to_images(&model.reconstruct(states)?.index_select(&idx, 0)?)?,
    ];
    for (_, r) in model.reconstruct_blocks(states)? {
        rows.push(plots::to_images(&r.index_select(&idx, 0)?)?);
    }
    Ok((rows, labels))
}

/// probe.json and the three figures in the run's plots/.
fn write_report(
    run: &Path,
    model: &WorldModel,
    task: &str,
    seen: &Read,
    episodes: usize,
    table: &R2Table,
) -> Result<()> {
    let plots_dir = run.join("plots");
    std::fs::create_dir_all(&plots_dir).map_err(|e| Error::io(&plots_dir, e))?;
    let blocks: Vec<String> = table.keys().cloned().collect();
    let groups: Vec<String> = table.values().next().map(|r| r.keys().cloned().collect()).unwrap_or_default();
    let values: Vec<Vec<f64>> = blocks.iter().map(|b| groups.iter().map(|g| table[b][g].mean).collect()).collect();
    let title = format!("{task}: held-out R^2 of a ridge read of each column's factors from each row's latent");
    plots::heatmap(&plots_dir.join("probe.png"), &title, &blocks, &groups, &values)?;
    if let Some((rows, labels)) = &seen.recon_rows {
        plots::frame_grid(&plots_dir.join("probe_recon.png"), rows, labels)?;
    }
    let reliance = reliance_maps(model, &seen.swap_states, &plots_dir)?;
    let means: BTreeMap<&String, BTreeMap<&String, f64>> =
        table.iter().map(|(b, row)| (b, row.iter().map(|(g, r)| (g, r.mean)).collect())).collect();
    let per_variable: BTreeMap<&String, BTreeMap<&String, &Vec<Option<f64>>>> =
        table.iter().map(|(b, row)| (b, row.iter().map(|(g, r)| (g, &r.per_variable)).collect())).collect();
    let out = json!({"task": task, "episodes": episodes, "steps": seen.is_train.len(), "r2": means, "r2_per_variable": per_variable, "decoder_reliance": reliance});
    std::fs::write(run.join("probe.json"), serde_json::to_string_pretty(&out).map_err(|e| Error::Msg(e.to_string()))?)
        .map_err(|e| Error::io(run, e))?;
    println!(
        "wrote {}, and probe.png, probe_recon.png and probe_reliance.png in {}",
        run.join("probe.json").display(),
        plots_dir.display()
    );
    Ok(())
}

/// Random ReLU features per block for the `.rf` rows.
const RANDOM_FEATURES: usize = 400;

/// Columns of the embedding's random projection that the `encoder.lagK` row stacks.
const PROJECTED_EMBEDDING: usize = 256;

/// Frames the decoder-reliance maps average over (from the first episodes).
const RELIANCE_ROWS: usize = 512;

/// The decoder-reliance map of every block on the stacked `states`, each row swapped with
/// the row half the set away (mostly another episode's): printed as totals, drawn to
/// `plots/probe_reliance.png` (one grey map per block, all on the largest map's scale), and
/// returned for `probe.json` as each block's total and its per-row sums (top to bottom).
fn reliance_maps(model: &WorldModel, states: &[State], plots_dir: &Path) -> Result<serde_json::Value> {
    let state = State::cat(states)?;
    let n = state.h[0].dim(0)? as u32;
    let partner = Tensor::new((0..n).map(|i| (i + n / 2) % n).collect::<Vec<u32>>().as_slice(), model.device())?;
    let maps = decoder_reliance(model, &state, &partner)?;
    let largest = maps
        .iter()
        .map(|(_, m)| m.max_all()?.to_scalar::<f32>())
        .collect::<candle_core::Result<Vec<_>>>()?
        .into_iter()
        .fold(1e-12f32, f32::max);
    let mut images = Vec::new();
    let mut out = serde_json::Map::new();
    print!("decoder reliance (squared change of the reconstruction, summed over pixels, when the block is swapped):");
    for (b, map) in &maps {
        let total = map.sum_all()?.to_scalar::<f32>()?;
        print!(" {} {total:.2}", b.name());
        out.insert(b.name().to_string(), json!({"total": total, "rows": map.sum(1)?.to_vec1::<f32>()?}));
        let grey = ((map / largest as f64)? - 0.5)?.unsqueeze(0)?.repeat((3, 1, 1))?.unsqueeze(0)?;
        images.extend(plots::to_images(&grey)?);
    }
    println!();
    let labels = Labels {
        rows: vec!["pixels changed by a swap".to_string()],
        cols: maps.iter().map(|(b, _)| format!("swap {}", b.name())).collect(),
    };
    plots::frame_grid(&plots_dir.join("probe_reliance.png"), &[images], &labels)?;
    Ok(serde_json::Value::Object(out))
}

fn print_table(table: &R2Table) {
    let groups: Vec<&String> = table.values().next().map(|r| r.keys().collect()).unwrap_or_default();
    print!("{:<6}", "R^2");
    for g in &groups {
        print!(" {g:>12}");
    }
    println!();
    for (block, row) in table {
        print!("{block:<6}");
        for g in &groups {
            print!(" {:>12.3}", row[*g].mean);
        }
        println!();
    }
}
