//! The crate's one error type.

/// Everything that can go wrong in ifactor-cip. Messages name what was wrong: the task, the
/// config key, the file.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An exception raised by an environment, with the Python message and the task name.
    #[error("environment {task}: {message}")]
    Env { task: String, message: String },
    /// The Python side could not be set up (no venv, wrong version, missing packages).
    #[error("python environment: {0}")]
    Python(String),
    /// A bad value for a config key or command-line option.
    #[error("config: {key}: {message}")]
    Config { key: String, message: String },
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Msg(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn config(key: impl Into<String>, message: impl Into<String>) -> Self {
        Error::Config { key: key.into(), message: message.into() }
    }

    pub fn io(path: impl AsRef<std::path::Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().display().to_string(), source }
    }
}
