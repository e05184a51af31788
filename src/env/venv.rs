//! Finding the project's Python environment and starting the embedded interpreter.
//!
//! `cip` embeds the interpreter it was built against and imports `envs_py` from the repo.
//! It finds the repo by walking up from the current directory, then from the executable,
//! to a directory holding `envs_py/`; the venv is `<repo>/.venv`, unless `CIP_VENV` names
//! another one. Nothing needs activating.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use pyo3::prelude::*;

use crate::error::{Error, Result};

/// Overrides the venv location.
pub const VENV_VAR: &str = "CIP_VENV";

#[derive(Debug, Clone)]
pub struct PythonEnv {
    pub repo: PathBuf,
    pub venv: PathBuf,
}

impl PythonEnv {
    pub fn python(&self) -> PathBuf {
        self.venv.join("bin").join("python")
    }
}

fn find_repo_from(start: &Path) -> Option<PathBuf> {
    start.ancestors().find(|d| d.join("envs_py").join("__init__.py").is_file()).map(Path::to_path_buf)
}

/// The checkout cip runs in: the first directory holding `envs_py`, above the working
/// directory or the binary.
pub fn repo() -> Result<PathBuf> {
    let starts =
        [std::env::current_dir().ok(), std::env::current_exe().ok().and_then(|p| p.parent().map(Path::to_path_buf))];
    starts.iter().flatten().find_map(|s| find_repo_from(s)).ok_or_else(|| {
        Error::Python("cannot find the envs_py package: run cip from inside the ifactor-cip checkout".into())
    })
}

/// Locate the repo and the venv (see the module docs).
pub fn locate() -> Result<PythonEnv> {
    let repo = repo()?;
    let venv = match std::env::var_os(VENV_VAR) {
        Some(v) => PathBuf::from(v),
        None => repo.join(".venv"),
    };
    if !venv.join("bin").join("python").exists() {
        return Err(Error::Python(format!(
            "no Python venv at {} (set {VENV_VAR}, or run scripts/setup.sh to create it)",
            venv.display()
        )));
    }
    Ok(PythonEnv { repo, venv })
}

static READY: OnceLock<std::result::Result<PythonEnv, String>> = OnceLock::new();

/// Start the interpreter once, with the venv's site-packages and the repo on `sys.path`.
pub fn init() -> Result<PythonEnv> {
    let message = |e: Error| match e {
        Error::Python(m) => m,
        other => other.to_string(),
    };
    READY.get_or_init(|| start().map_err(message)).clone().map_err(Error::Python)
}

fn start() -> Result<PythonEnv> {
    let env = locate()?;
    // Subprocesses (vector workers, the GL probe) must run the venv's interpreter, not cip.
    std::env::set_var("CIP_PYTHON", env.python());
    super::python_thread::with_python(|py| -> PyResult<()> {
        let sys = py.import("sys")?;
        let (major, minor): (u32, u32) = (sys.getattr("version_info")?.get_item(0)?.extract()?, sys.getattr("version_info")?.get_item(1)?.extract()?);
        let site_packages = env.venv.join("lib").join(format!("python{major}.{minor}")).join("site-packages");
        if !site_packages.is_dir() {
            return Err(pyo3::exceptions::PyRuntimeError::new_err(format!(
                "{} has no Python {major}.{minor} site-packages (cip was built against Python {major}.{minor}); recreate it with scripts/setup.sh",
                env.venv.display()
            )));
        }
        sys.setattr("argv", vec!["cip"])?;
        sys.setattr("executable", env.python().to_string_lossy().to_string())?;
        py.import("site")?.call_method1("addsitedir", (site_packages.to_string_lossy().to_string(),))?;
        sys.getattr("path")?.call_method1("insert", (0, env.repo.to_string_lossy().to_string()))?;
        Ok(())
    })
    .map_err(|e| Error::Python(e.to_string()))?;
    Ok(env)
}
