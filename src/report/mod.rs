//! `cip report DIR...`: a sweep's results with honest uncertainty. Per task and agent over
//! seeds, the mean, median and interquartile mean with 95% stratified bootstrap confidence
//! intervals (rliable's definitions, [`stats`]); across tasks, the IQM of normalised scores
//! where a normalisation is given; the probability of improvement of each agent over a
//! baseline; and curves per task with 95% bands. It reads only what the runs wrote
//! (metrics.jsonl, config.toml), and lists unfinished runs with the step they reached and
//! finished runs that do not log the metric. Several sweeps report as one (an ablation sweep
//! beside the main one): each run's variant then also names the sweep-wide `--set`s that
//! tell its sweep from the others.

pub mod stats;

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use crate::error::{Error, Result};
use crate::sweep::{Cell, Sweep};
use crate::train::plots::{self, BandPoint};
use crate::train::row::parse_row;
use crate::train::run_dir::run_config;
use stats::Scores;

/// What `cip report` reports.
#[derive(Debug, Clone, clap::Args)]
pub struct Options {
    /// The metrics column scored.
    #[arg(long, default_value = "eval_return")]
    pub metric: String,
    /// The env step scored: each run's last value of the metric logged at or before it
    /// (default: the run's length, train.env_steps).
    #[arg(long, value_name = "ENV_STEPS")]
    pub at: Option<u64>,
    /// The variant the others are compared with (probability of improvement), e.g. sac.
    #[arg(long)]
    pub baseline: Option<String>,
    /// Bootstrap resamples of every interval.
    #[arg(long, default_value_t = 50_000)]
    pub reps: usize,
    /// A TOML file of `"<task>" = { random = R, reference = S }`: scores are normalised to
    /// (score - R) / (S - R) for the aggregate across tasks.
    #[arg(long, value_name = "FILE.toml")]
    pub normalise: Option<PathBuf>,
}

/// One run of the sweep, read back.
struct Run {
    name: String,
    task: String,
    /// What the grid varies besides the task: e.g. `cip_sac`, or `cip.lambda=0.5`.
    variant: String,
    /// The metric at the scored step, or None where the run has not reached it.
    score: Option<f64>,
    /// The last env step the run logged.
    reached: u64,
    /// The env step it is scored at.
    at: u64,
    /// Every metric its rows hold.
    logged: BTreeSet<String>,
    curve: Vec<(f64, f64)>,
}

/// The grid axes of `cell` other than the task, as a label: the agent's name alone for an
/// `agent` axis, `key=value` for others; the agent's name where only tasks vary.
fn variant(sweep: &Sweep, cell: &Cell, agent: &str) -> String {
    let parts: Vec<String> = sweep
        .grid
        .iter()
        .filter(|axis| axis.key != "env.task")
        .filter_map(|axis| {
            let value = cell.sets.iter().rev().find_map(|s| s.strip_prefix(&format!("{}=", axis.key)))?;
            Some(if axis.key == "agent" { value.to_string() } else { format!("{}={value}", axis.key) })
        })
        .collect();
    if parts.is_empty() {
        agent.to_string()
    } else {
        parts.join(", ")
    }
}

/// The sweep-wide `--set`s of `sweep` that not every one of `all` shares, as a label suffix
/// (`, cip.augment=false`); agent and task are named by the variant and the table already.
fn distinguishing_sets(sweep: &Sweep, all: &[Sweep]) -> String {
    let named = |s: &&String| !s.starts_with("agent=") && !s.starts_with("env.task=");
    let distinct = |s: &&String| !all.iter().all(|other| other.sets.contains(s));
    sweep.sets.iter().filter(named).filter(distinct).map(|s| format!(", {s}")).collect()
}

/// Every run of the sweeps in `dirs`, read back; with several sweeps a run's name leads with
/// its sweep's directory name and its variant ends with [`distinguishing_sets`].
fn read_runs(dirs: &[PathBuf], opts: &Options) -> Result<Vec<Run>> {
    let sweeps: Vec<Sweep> = dirs.iter().map(|d| Sweep::read(d)).collect::<Result<_>>()?;
    let mut runs = Vec::new();
    for (dir, sweep) in dirs.iter().zip(&sweeps) {
        let (prefix, suffix) = match sweeps.len() {
            1 => (String::new(), String::new()),
            _ => {
                let name = dir.file_name().map_or_else(|| dir.display().to_string(), |n| n.to_string_lossy().into());
                (format!("{name}/"), distinguishing_sets(sweep, &sweeps))
            }
        };
        for cell in &sweep.runs {
            let mut run = read_run(dir, sweep, cell, opts)?;
            run.name.insert_str(0, &prefix);
            run.variant.push_str(&suffix);
            runs.push(run);
        }
    }
    Ok(runs)
}

fn read_run(dir: &Path, sweep: &Sweep, cell: &Cell, opts: &Options) -> Result<Run> {
    let run = dir.join(&cell.name);
    let cfg = run_config(&run)?;
    let path = run.join("metrics.jsonl");
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(Error::io(&path, e)),
    };
    let (mut curve, mut reached, mut logged) = (Vec::new(), 0u64, BTreeSet::new());
    for (i, line) in text.lines().enumerate() {
        let row = parse_row(line).map_err(|e| Error::Msg(format!("{}:{}: {e}", path.display(), i + 1)))?;
        logged.extend(row.keys().cloned());
        let step = row.get("env_steps").copied().unwrap_or(0.0);
        reached = reached.max(step as u64);
        if let Some(&v) = row.get(&opts.metric).filter(|v| v.is_finite()) {
            curve.push((step, v));
        }
    }
    let at = opts.at.unwrap_or(cfg.train.env_steps as u64);
    let score = if reached >= at { curve.iter().rev().find(|(s, _)| *s as u64 <= at).map(|p| p.1) } else { None };
    let variant = variant(sweep, cell, cfg.agent.name());
    Ok(Run { name: cell.name.clone(), task: cfg.env.task.clone(), variant, score, reached, at, logged, curve })
}

/// Point estimate and 95% interval of `f` on one variant's scores.
fn estimate(scores: &Scores, f: fn(&Scores) -> f64, reps: usize, rng: &mut ChaCha8Rng) -> [f64; 3] {
    let (lo, hi) = stats::interval(&[scores], &|a| f(&a[0]), reps, 0.95, rng);
    [f(scores), lo, hi]
}

/// Final scores by task, then variant, over seeds.
type ByTask = BTreeMap<String, BTreeMap<String, Vec<f64>>>;

/// `scores[run][task]` of one variant over every task, if it has the same number of
/// finished runs on each.
fn matrix(by_task: &ByTask, variant: &str, norm: &Norms) -> Option<Scores> {
    let columns: Vec<Vec<f64>> = by_task
        .iter()
        .map(|(task, variants)| variants.get(variant).map(|s| s.iter().map(|&v| norm.apply(task, v)).collect()))
        .collect::<Option<_>>()?;
    let runs = columns.first()?.len();
    if runs == 0 || columns.iter().any(|c| c.len() != runs) {
        return None;
    }
    Some((0..runs).map(|r| columns.iter().map(|c| c[r]).collect()).collect())
}

/// Per-task normalisation: (score - random) / (reference - random).
struct Norms(BTreeMap<String, (f64, f64)>);

impl Norms {
    fn read(path: Option<&Path>) -> Result<Norms> {
        let Some(path) = path else { return Ok(Norms(BTreeMap::new())) };
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let table: toml::Table = toml::from_str(&text).map_err(|e| Error::Msg(format!("{}: {e}", path.display())))?;
        let mut out = BTreeMap::new();
        for (task, v) in table {
            let get = |k: &str| v.get(k).and_then(|x| x.as_float().or(x.as_integer().map(|i| i as f64)));
            match (get("random"), get("reference")) {
                (Some(r), Some(s)) if s != r => out.insert(task, (r, s)),
                _ => {
                    let message = format!("in {} needs numbers random and reference that differ", path.display());
                    return Err(Error::config(task, message));
                }
            };
        }
        Ok(Norms(out))
    }

    fn apply(&self, task: &str, v: f64) -> f64 {
        self.0.get(task).map_or(v, |&(r, s)| (v - r) / (s - r))
    }
}

/// `cip report`: the report of the sweeps in `dirs` (at least one); write report.md,
/// report.json and plots/report_<task>.png in the first, and return report.md's text.
pub fn report(dirs: &[PathBuf], opts: &Options) -> Result<String> {
    if opts.reps < 100 {
        return Err(Error::config("--reps", format!("is {}; intervals need at least 100 resamples", opts.reps)));
    }
    let Some(dir) = dirs.first() else { return Err(Error::Msg("cip report needs a sweep directory".into())) };
    let runs = read_runs(dirs, opts)?;
    let logged: BTreeSet<&String> = runs.iter().flat_map(|r| &r.logged).collect();
    if !logged.is_empty() && !logged.contains(&opts.metric) {
        let names: Vec<&str> = logged.iter().map(|k| k.as_str()).collect();
        return Err(Error::config("--metric", format!("no run logs {:?}; they log {}", opts.metric, names.join(", "))));
    }
    let norms = Norms::read(opts.normalise.as_deref())?;
    let mut by_task = ByTask::new();
    for r in &runs {
        if let Some(s) = r.score {
            by_task.entry(r.task.clone()).or_default().entry(r.variant.clone()).or_default().push(s);
        }
    }
    if let (Some(path), Some(task)) = (&opts.normalise, by_task.keys().find(|t| !norms.0.contains_key(*t))) {
        let message = format!("has no entry in {}: every task needs its random and reference", path.display());
        return Err(Error::config(task, message));
    }
    let variants: BTreeSet<&str> = runs.iter().map(|r| r.variant.as_str()).collect();
    if let Some(b) = opts.baseline.as_deref().filter(|b| !variants.contains(b)) {
        return Err(Error::config(
            "--baseline",
            format!("{b:?} is not a variant of the sweeps (they are {variants:?})"),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let at = opts.at.map_or(" at each run's end".into(), |a| format!(" at {a} env steps"));
    let mut md = format!(
        "# Report: {}\n\nMetric `{}`{at}; 95% stratified bootstrap intervals, {} resamples.\n\n",
        dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>().join(", "),
        opts.metric,
        opts.reps
    );
    let tasks = per_task_tables(&by_task, opts, &mut rng, &mut md);
    let aggregate = aggregate_table(&by_task, &norms, opts, &mut rng, &mut md);
    unscored_lists(&runs, &opts.metric, &mut md);
    curves(dir, &runs, &opts.metric, &mut md)?;
    let unscored = |finished: bool| -> Vec<_> {
        let of = runs.iter().filter(|r| r.score.is_none() && (r.reached >= r.at) == finished);
        of.map(|r| json!({"run": r.name, "env_steps": r.reached})).collect()
    };
    let json = json!({"metric": opts.metric, "at": opts.at, "reps": opts.reps, "tasks": tasks,
        "aggregate": aggregate, "unfinished": unscored(false), "without_metric": unscored(true)});
    let write = |name: &str, text: &str| std::fs::write(dir.join(name), text).map_err(|e| Error::io(dir.join(name), e));
    write("report.md", &md)?;
    write("report.json", &serde_json::to_string_pretty(&json).expect("plain json"))?;
    Ok(md)
}

fn fmt_ci([v, lo, hi]: [f64; 3]) -> String {
    format!("{v:.3} [{lo:.3}, {hi:.3}]")
}

/// One table per task: each variant's mean, median and IQM over seeds.
fn per_task_tables(by_task: &ByTask, opts: &Options, rng: &mut ChaCha8Rng, md: &mut String) -> serde_json::Value {
    let mut out = serde_json::Map::new();
    for (task, variants) in by_task {
        let _ = writeln!(md, "## {task}\n\n| variant | runs | mean | median | IQM |\n|---|---|---|---|---|");
        let mut rows = serde_json::Map::new();
        for (variant, scores) in variants {
            let s: Scores = scores.iter().map(|&v| vec![v]).collect();
            let estimators = [stats::mean, stats::median_of_scores, stats::iqm];
            let [mean, median, iqm] = estimators.map(|f| estimate(&s, f, opts.reps, rng));
            let _ = writeln!(
                md,
                "| {variant} | {} | {} | {} | {} |",
                scores.len(),
                fmt_ci(mean),
                fmt_ci(median),
                fmt_ci(iqm)
            );
            rows.insert(variant.clone(), json!({"scores": scores, "mean": mean, "median": median, "iqm": iqm}));
        }
        md.push('\n');
        out.insert(task.clone(), serde_json::Value::Object(rows));
    }
    serde_json::Value::Object(out)
}

/// Across tasks: each variant's median, IQM and mean of (normalised) scores, the optimality
/// gap where scores are normalised, and the probability of improvement over the baseline.
fn aggregate_table(
    by_task: &ByTask,
    norms: &Norms,
    opts: &Options,
    rng: &mut ChaCha8Rng,
    md: &mut String,
) -> serde_json::Value {
    let variants: BTreeSet<&String> = by_task.values().flat_map(|v| v.keys()).collect();
    let normalised = !norms.0.is_empty();
    // Raw scores of tasks on different scales would be ruled by the largest; the probability
    // of improvement compares within each task and needs no common scale.
    let comparable = normalised || by_task.len() == 1;
    let baseline = opts.baseline.as_deref().unwrap_or("baseline");
    let scale = if normalised { "normalised scores" } else { "raw scores" };
    let _ = writeln!(md, "## Across tasks ({scale})\n");
    if !comparable {
        let _ =
            writeln!(md, "The median, IQM and mean across tasks need `--normalise`: raw returns differ in scale.\n");
    }
    let _ = writeln!(
        md,
        "| variant | median | IQM | mean | optimality gap | P(variant > {baseline}) |\n|---|---|---|---|---|---|"
    );
    let base = opts.baseline.as_deref().and_then(|b| matrix(by_task, b, norms));
    let mut out = serde_json::Map::new();
    for variant in variants {
        let Some(m) = matrix(by_task, variant, norms) else {
            let _ = writeln!(md, "| {variant} | (not the same number of finished runs on every task) | | | | |");
            continue;
        };
        let [median, iqm, mean] =
            [stats::median, stats::iqm, stats::mean].map(|f| comparable.then(|| estimate(&m, f, opts.reps, rng)));
        let gap = normalised.then(|| estimate(&m, stats::optimality_gap, opts.reps, rng));
        let poi = base.as_ref().filter(|_| variant != baseline).map(|b| {
            let f = |s: &[Scores]| stats::probability_of_improvement(&s[0], &s[1]);
            let (lo, hi) = stats::interval(&[&m, b], &f, opts.reps, 0.95, rng);
            [stats::probability_of_improvement(&m, b), lo, hi]
        });
        let cells = [median, iqm, mean, gap, poi].map(|c| c.map(fmt_ci).unwrap_or_default());
        let _ = writeln!(md, "| {variant} | {} |", cells.join(" | "));
        let row = json!({"median": median, "iqm": iqm, "mean": mean, "optimality_gap": gap, "probability_of_improvement": poi});
        out.insert(variant.clone(), row);
    }
    md.push('\n');
    serde_json::Value::Object(out)
}

/// The runs the tables leave out: those short of the scored step, and those that reached it
/// without logging the metric (a success rate on a task that has none).
fn unscored_lists(runs: &[Run], metric: &str, md: &mut String) {
    let short: Vec<&Run> = runs.iter().filter(|r| r.score.is_none() && r.reached < r.at).collect();
    let silent: Vec<&Run> = runs.iter().filter(|r| r.score.is_none() && r.reached >= r.at).collect();
    if !short.is_empty() {
        let _ = writeln!(md, "## Unfinished runs (not in the tables)\n");
        for r in short {
            let _ = writeln!(md, "- {}: {} env steps", r.name, r.reached);
        }
        md.push('\n');
    }
    if !silent.is_empty() {
        let _ = writeln!(md, "## Runs without `{metric}` at their scored step (not in the tables)\n");
        for r in silent {
            let _ = writeln!(md, "- {}", r.name);
        }
        md.push('\n');
    }
}

/// Per task, each variant's mean curve over its finished runs with a 95% band (a bootstrap
/// of the mean at every step they all logged), in plots/report_<task>.png.
fn curves(dir: &Path, runs: &[Run], metric: &str, md: &mut String) -> Result<()> {
    let finished: Vec<&Run> = runs.iter().filter(|r| r.score.is_some()).collect();
    let tasks: BTreeSet<&str> = finished.iter().map(|r| r.task.as_str()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for task in tasks {
        let variants: BTreeSet<&str> = finished.iter().filter(|r| r.task == task).map(|r| r.variant.as_str()).collect();
        let series: Vec<(String, Vec<BandPoint>)> = variants
            .into_iter()
            .map(|variant| {
                let of = finished.iter().filter(|r| r.task == task && r.variant == variant);
                (variant.to_string(), band(&of.map(|r| r.curve.as_slice()).collect::<Vec<_>>(), &mut rng))
            })
            .collect();
        let file = format!("plots/report_{}.png", task.replace('/', "_"));
        std::fs::create_dir_all(dir.join("plots")).map_err(|e| Error::io(dir.join("plots"), e))?;
        let title = format!("{task}: mean over seeds, 95% interval");
        plots::bands(&dir.join(&file), &title, ["env steps", metric], &series)?;
        let _ = writeln!(md, "![{task}]({file})\n");
    }
    Ok(())
}

/// The mean of `curves` with a 95% bootstrap interval at every step all of them logged.
fn band(curves: &[&[(f64, f64)]], rng: &mut ChaCha8Rng) -> Vec<BandPoint> {
    let value = |c: &[(f64, f64)], step: f64| c.iter().find(|p| p.0 == step).map(|p| p.1);
    let steps = curves[0].iter().map(|p| p.0).filter(|&s| curves.iter().all(|c| value(c, s).is_some()));
    steps
        .map(|s| {
            let at: Scores = curves.iter().map(|c| vec![value(c, s).expect("a common step")]).collect();
            let [mean, low, high] = estimate(&at, stats::mean, 2000, rng);
            BandPoint { x: s, mean, low, high }
        })
        .collect()
}
