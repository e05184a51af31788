//! DirectLiNGAM parity: our causal order, zero pattern and coefficients against the Python
//! `lingam` package (in the venv) on data from random sparse DAGs with non-Gaussian noise.

use std::process::Command;

use ifactor_cip::cip::lingam;
use ifactor_cip::env::venv;
use rand::{Rng, SeedableRng};

/// n samples of x = (I - B)^-1 e for a random DAG B over p variables (edge probability 0.3,
/// weights +-[0.5, 1.5]) and noise e = u^3, u uniform in [-1, 1]. Returns columns.
fn sample(p: usize, n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..p).collect();
    for i in (1..p).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let mut b = vec![vec![0f64; p]; p];
    for a in 0..p {
        for c in 0..a {
            if rng.random::<f64>() < 0.3 {
                let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
                b[order[a]][order[c]] = sign * rng.random_range(0.5..1.5);
            }
        }
    }
    let mut cols = vec![vec![0f64; n]; p];
    for s in 0..n {
        for &v in &order {
            let e: f64 = rng.random_range(-1.0f64..1.0).powi(3);
            cols[v][s] = e + (0..p).map(|u| b[v][u] * cols[u][s]).sum::<f64>();
        }
    }
    cols
}

#[test]
fn matches_the_lingam_package() {
    let python = venv::locate().expect("the venv").python();
    let dir = std::env::temp_dir().join(format!("cip-lingam-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (seed, (p, n)) in [(5usize, 2000usize), (8, 3000), (10, 2000), (6, 1000)].into_iter().enumerate() {
        let cols = sample(p, n, seed as u64);
        let csv = dir.join(format!("data{seed}.csv"));
        let mut text = (0..p).map(|i| format!("v{i}")).collect::<Vec<_>>().join(",") + "\n";
        for s in 0..n {
            text += &cols.iter().map(|c| format!("{:e}", c[s])).collect::<Vec<_>>().join(",");
            text.push('\n');
        }
        std::fs::write(&csv, text).unwrap();
        let script = "import sys, json, numpy as np, lingam\nX = np.loadtxt(sys.argv[1], delimiter=',', skiprows=1)\nm = lingam.DirectLiNGAM().fit(X)\nprint(json.dumps({'order': [int(i) for i in m.causal_order_], 'B': m.adjacency_matrix_.tolist()}))";
        let out = Command::new(&python).args(["-c", script]).arg(&csv).output().expect("run python");
        assert!(out.status.success(), "lingam failed: {}", String::from_utf8_lossy(&out.stderr));
        let theirs: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let (_, read) = lingam::read_csv(&csv).unwrap();
        let ours = lingam::fit(&read);
        let order: Vec<usize> = theirs["order"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(ours.causal_order, order, "case {seed}: causal order");
        for i in 0..p {
            for j in 0..p {
                let t = theirs["B"][i][j].as_f64().unwrap();
                let o = ours.adjacency[i][j];
                assert_eq!(o == 0.0, t == 0.0, "case {seed}: zero pattern at B[{i}][{j}]: ours {o}, lingam {t}");
                assert!((o - t).abs() < 1e-3, "case {seed}: B[{i}][{j}] ours {o}, lingam {t}");
            }
        }
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_csvs_get_clear_errors() {
    let dir = std::env::temp_dir().join(format!("cip-badcsv-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        ("ragged.csv", "a,b\n1,2\n3\n4,5\n", "line 3 has 1 cells, the header has 2"),
        ("text.csv", "a,b\n1,2\n3,x\n4,5\n", "line 3, column b: \"x\" is not a number"),
        ("constant.csv", "a,b\n1,2\n3,2\n4,2\n", "column b is constant"),
        ("short.csv", "a,b,c\n1,2,3\n3,4,1\n", "more rows than variables"),
    ];
    for (name, text, message) in cases {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let err = lingam::read_csv(&path).unwrap_err().to_string();
        assert!(err.contains(message) && err.contains(name), "{name}: {err}");
    }
    std::fs::remove_dir_all(dir).ok();
}
