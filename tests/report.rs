//! `cip report`: its estimators against the rliable package (in the venv), and the report of a
//! real sweep, checked against the runs' own metrics.

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::TINY_STATE;

use ifactor_cip::env::venv;
use ifactor_cip::report::stats::{self, Scores};
use rand::{Rng, SeedableRng};

const RELIABLE: &str = r#"
import json, sys, warnings
import numpy as np
from rliable import library as rly, metrics
d = json.load(open(sys.argv[1]))
x, y, reps = np.array(d["x"]), np.array(d["y"]), d["reps"]
warnings.simplefilter("ignore")  # arch's notice that random_state is deprecated
rs = np.random.RandomState(0)
out = {}
estimators = {"mean": metrics.aggregate_mean, "median": metrics.aggregate_median, "iqm": metrics.aggregate_iqm,
              "gap": lambda s: metrics.aggregate_optimality_gap(s / 4.0)}
for name, f in estimators.items():
    point, ci = rly.get_interval_estimates({"x": x}, lambda s: np.array([f(s)]), reps=reps, random_state=rs)
    out[name] = [float(point["x"][0]), float(ci["x"][0][0]), float(ci["x"][1][0])]
point, ci = rly.get_interval_estimates({"xy": (x, y)}, metrics.probability_of_improvement, reps=reps, random_state=rs)
out["poi"] = [float(point["xy"]), float(ci["xy"][0]), float(ci["xy"][1])]
print(json.dumps(out))
"#;

/// Skewed scores with ties: `runs` runs of `tasks` tasks, a few of them outliers.
fn draw(runs: usize, tasks: usize, shift: f64, rng: &mut impl Rng) -> Scores {
    (0..runs)
        .map(|_| {
            (0..tasks)
                .map(|t| {
                    let v: f64 = rng.random_range(0.0..1.0);
                    let outlier = if rng.random_range(0.0..1.0) < 0.1 { 5.0 } else { 0.0 };
                    ((v * v + shift + outlier + t as f64) * 4.0).round() / 4.0
                })
                .collect()
        })
        .collect()
}

#[test]
fn estimates_and_intervals_match_rliable() {
    let python = venv::locate().expect("the venv").python();
    let dir = std::env::temp_dir().join(format!("cip-rliable-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let reps = 10_000;
    for (case, (runs_x, runs_y, tasks)) in [(10usize, 10usize, 3usize), (5, 8, 1)].into_iter().enumerate() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(case as u64);
        let (x, y) = (draw(runs_x, tasks, 0.2, &mut rng), draw(runs_y, tasks, 0.0, &mut rng));
        let input = dir.join(format!("case{case}.json"));
        std::fs::write(&input, serde_json::json!({"x": x, "y": y, "reps": reps}).to_string()).unwrap();
        let out = Command::new(&python).args(["-c", RELIABLE]).arg(&input).output().expect("run python");
        assert!(out.status.success(), "rliable failed: {}", String::from_utf8_lossy(&out.stderr));
        let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let gap = |s: &Scores| stats::optimality_gap(&s.iter().map(|r| r.iter().map(|v| v / 4.0).collect()).collect());
        let ours: [(&str, f64, Vec<f64>); 5] = [
            ("gap", gap(&x), stats::bootstrap(&[&x], &|s| gap(&s[0]), reps, &mut rng)),
            ("mean", stats::mean(&x), stats::bootstrap(&[&x], &|s| stats::mean(&s[0]), reps, &mut rng)),
            ("median", stats::median(&x), stats::bootstrap(&[&x], &|s| stats::median(&s[0]), reps, &mut rng)),
            ("iqm", stats::iqm(&x), stats::bootstrap(&[&x], &|s| stats::iqm(&s[0]), reps, &mut rng)),
            ("poi", stats::probability_of_improvement(&x, &y), {
                let f = |s: &[Scores]| stats::probability_of_improvement(&s[0], &s[1]);
                stats::bootstrap(&[&x, &y], &f, reps, &mut rng)
            }),
        ];
        for (name, point, values) in ours {
            let t: Vec<f64> = theirs[name].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert!((point - t[0]).abs() < 1e-12, "case {case} {name}: point ours {point}, rliable {}", t[0]);
            // The two bootstraps draw different resamples, so their bounds differ by Monte Carlo
            // noise, and on tied scores the bootstrap values are atoms: a bound can move by a
            // whole atom. Compare in quantile level instead: rliable's 2.5% and 97.5% bounds
            // must lie within two percentile points of the same levels of our distribution (the
            // level's standard error at 10,000 resamples is about 0.16 points).
            for (bound, level) in [(t[1], 2.5), (t[2], 97.5)] {
                let (below, above) = (stats::percentile(&values, level - 2.0), stats::percentile(&values, level + 2.0));
                assert!(
                    below - 1e-12 <= bound && bound <= above + 1e-12,
                    "case {case} {name}: rliable's {level}% bound {bound} is outside our [{below}, {above}]"
                );
            }
        }
    }
    std::fs::remove_dir_all(dir).ok();
}

fn cip() -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_cip"));
    cmd.current_dir(env!("CARGO_MANIFEST_DIR"));
    cmd
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

/// Each run's last `eval_return` in its metrics.jsonl.
fn final_eval(run: &Path) -> f64 {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    text.lines()
        .rev()
        .find_map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["eval_return"].as_f64())
        .expect("an eval_return")
}

/// Beside [`common::TINY_STATE`]: the length and schedule of every run here.
const TINY: &[&str] =
    &["--set", "train.env_steps=600", "--set", "train.checkpoint_every=600", "--set", "eval.every=300"];

const TASKS: [&str; 2] = ["dmc_state/cartpole_swingup", "dmc_state/reacher_hard"];

#[test]
fn a_sweeps_report_holds_its_runs_scores_and_lists_the_unfinished() {
    let base = std::env::temp_dir().join(format!("cip-report-{}", std::process::id()));
    let out = base.join("sw");
    let made = cip()
        .args(["sweep", "--config", "configs/state/cpu.toml", "--grid", "agent=sac,cip_sac", "--grid"])
        .arg(format!("env.task={}", TASKS.join(",")))
        .args(["--seeds", "0-1", "--jobs", "2", "--out"])
        .arg(&out)
        .args(TINY_STATE)
        .args(TINY)
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", text(&made));
    let report = |extra: &[&str]| cip().arg("report").arg(&out).args(["--reps", "2000"]).args(extra).output().unwrap();
    let poi = normalised_report_scores_each_runs_last_evaluation(&base, &out, &report);
    raw_report_pools_only_the_probability_of_improvement(&base, &out, poi, &report);
    an_ablation_sweep_reports_beside_the_main_one(&base, &out);
    partial_runs_and_bad_input_are_named(&base, &out, &report);
    std::fs::remove_dir_all(base).ok();
}

/// `cip report` on the sweep `out` with these extra arguments.
type Report<'a> = dyn Fn(&[&str]) -> Output + 'a;

/// With a normalisation: each run's last `eval_return` per cell, means inside their
/// intervals, the IQM of the normalised scores across tasks; returns P(cip_sac > sac).
fn normalised_report_scores_each_runs_last_evaluation(base: &Path, out: &Path, report: &Report) -> f64 {
    let norms = base.join("norms.toml");
    std::fs::write(
        &norms,
        format!(
            "\"{}\" = {{ random = 0, reference = 1000 }}\n\"{}\" = {{ random = 0.0, reference = 500.0 }}\n",
            TASKS[0], TASKS[1]
        ),
    )
    .unwrap();
    let done = report(&["--baseline", "sac", "--normalise", norms.to_str().unwrap()]);
    assert!(done.status.success(), "{}", text(&done));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let mut normalised = Vec::new();
    for (task, reference) in TASKS.iter().zip([1000.0, 500.0]) {
        for agent in ["sac", "cip_sac"] {
            let cell = &json["tasks"][task][agent];
            let want: Vec<f64> =
                (0..2).map(|s| final_eval(&out.join(format!("{agent}-{}-seed{s}", task.replace('/', "_"))))).collect();
            let got: Vec<f64> = cell["scores"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_eq!(got, want, "{task} {agent}: the scores are each run's last eval_return");
            let [mean, lo, hi] = [0, 1, 2].map(|i| cell["mean"][i].as_f64().unwrap());
            assert!((mean - (want[0] + want[1]) / 2.0).abs() < 1e-9 && lo <= mean && mean <= hi, "{cell}");
            if agent == "cip_sac" {
                normalised.extend(want.iter().map(|v| v / reference));
            }
        }
        assert!(out.join(format!("plots/report_{}.png", task.replace('/', "_"))).is_file());
    }
    // Four normalised scores: the IQM keeps the middle two.
    normalised.sort_by(f64::total_cmp);
    let iqm = json["aggregate"]["cip_sac"]["iqm"][0].as_f64().unwrap();
    assert!((iqm - (normalised[1] + normalised[2]) / 2.0).abs() < 1e-12, "IQM {iqm} of {normalised:?}");
    let poi = json["aggregate"]["cip_sac"]["probability_of_improvement"][0].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&poi) && json["aggregate"]["sac"]["probability_of_improvement"].is_null());

    poi
}

/// Without a normalisation only the probability of improvement is pooled over the tasks,
/// and a normalisation that misses a task is refused by name.
fn raw_report_pools_only_the_probability_of_improvement(base: &Path, out: &Path, poi: f64, report: &Report) {
    let raw = report(&["--baseline", "sac"]);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let pooled = &json["aggregate"]["cip_sac"];
    assert!(raw.status.success() && pooled["iqm"].is_null() && pooled["mean"].is_null(), "{pooled}");
    assert_eq!(pooled["probability_of_improvement"][0].as_f64(), Some(poi));
    assert!(text(&raw).contains("need `--normalise`"), "{}", text(&raw));
    let one_task = base.join("one_task.toml");
    std::fs::write(&one_task, format!("\"{}\" = {{ random = 0, reference = 1000 }}\n", TASKS[0])).unwrap();
    let missing = report(&["--normalise", one_task.to_str().unwrap()]);
    let why = text(&missing);
    assert!(!missing.status.success() && why.contains(TASKS[1]) && why.contains("has no entry in"), "{why}");
}

/// An ablation's own sweep (`--set cip.augment=false`) reported with the main one: its runs
/// form a variant named by that set, written into the first sweep's report.
fn an_ablation_sweep_reports_beside_the_main_one(base: &Path, out: &Path) {
    let ablation = base.join("no_aug");
    let made = cip()
        .args(["sweep", "--config", "configs/state/cpu.toml", "--set", "agent=cip_sac", "--set"])
        .arg(format!("env.task={}", TASKS[0]))
        .args(["--set", "cip.augment=false", "--seeds", "0-1", "--jobs", "2", "--out"])
        .arg(&ablation)
        .args(TINY_STATE)
        .args(TINY)
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", text(&made));
    let both =
        cip().arg("report").args([out, &ablation]).args(["--reps", "2000", "--baseline", "sac"]).output().unwrap();
    assert!(both.status.success(), "{}", text(&both));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let cells = json["tasks"][TASKS[0]].as_object().unwrap();
    let names: Vec<&str> = cells.keys().map(String::as_str).collect();
    assert_eq!(names, ["cip_sac", "cip_sac, cip.augment=false", "sac"], "{}", text(&both));
    let want: Vec<f64> = (0..2).map(|s| final_eval(&ablation.join(format!("seed{s}")))).collect();
    let got: Vec<f64> =
        cells["cip_sac, cip.augment=false"]["scores"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(got, want, "the ablation's scores are its runs' last eval_return");
    assert!(!ablation.join("report.json").exists(), "the report goes into the first sweep only");
}

/// A run cut short, or one that does not log the metric, leaves the tables and is listed;
/// a mistyped metric or baseline and a directory that is no sweep are refused by name.
fn partial_runs_and_bad_input_are_named(base: &Path, out: &Path, report: &Report) {
    // A run whose log stops at 400 env steps, as an interrupted one does, leaves the tables.
    let cut = out.join("sac-dmc_state_reacher_hard-seed1/metrics.jsonl");
    let kept: Vec<String> = std::fs::read_to_string(&cut)
        .unwrap()
        .lines()
        .filter(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["env_steps"].as_f64().unwrap() <= 400.0)
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&cut, kept.concat()).unwrap();
    let partial = report(&[]);
    let md = text(&partial);
    assert!(partial.status.success() && md.contains("- sac-dmc_state_reacher_hard-seed1: 400 env steps"), "{md}");
    assert!(md.contains("| sac | (not the same number of finished runs on every task)"), "{md}");

    // A finished run that does not log the metric is listed apart from the unfinished ones.
    let quiet = out.join("cip_sac-dmc_state_cartpole_swingup-seed0/metrics.jsonl");
    let stripped: Vec<String> = std::fs::read_to_string(&quiet)
        .unwrap()
        .lines()
        .map(|l| {
            let mut row: serde_json::Map<String, serde_json::Value> = serde_json::from_str(l).unwrap();
            row.remove("eval_return");
            format!("{}\n", serde_json::Value::Object(row))
        })
        .collect();
    std::fs::write(&quiet, stripped.concat()).unwrap();
    let md = text(&report(&[]));
    let apart = md.split("## Runs without `eval_return`").nth(1).unwrap_or_else(|| panic!("{md}"));
    assert!(apart.contains("- cip_sac-dmc_state_cartpole_swingup-seed0\n"), "{md}");
    let typo = report(&["--metric", "eval_retrun"]);
    assert!(!typo.status.success() && text(&typo).contains("no run logs \"eval_retrun\""), "{}", text(&typo));

    let unknown = report(&["--baseline", "ppo"]);
    assert!(
        !unknown.status.success() && text(&unknown).contains("--baseline: \"ppo\" is not a variant"),
        "{}",
        text(&unknown)
    );
    let nowhere = cip().args(["report"]).arg(base).output().unwrap();
    assert!(!nowhere.status.success() && text(&nowhere).contains("sweep.toml"), "{}", text(&nowhere));
}
