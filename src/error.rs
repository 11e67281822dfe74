//! The library's error type. Every variant says what went wrong and what to do; `exit_code`
//! maps it to the process exit status (2 for bad input, 1 for a failed check or run).

use std::path::PathBuf;

/// An invalid run file: where (file, line, column, key) and what to do.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// The file as the user named it.
    pub file: String,
    /// 1-based line and column, when the key is written in the file.
    pub location: Option<(usize, usize)>,
    /// Dotted key path (`iapf.r1_m`, `formation.edges[2].to`), when known.
    pub key: Option<String>,
    /// What is wrong and what to do.
    pub message: String,
    /// Further problems of the same file found in the same pass (each section's first, up to
    /// [`ConfigError::MAX`] in all), printed one per line after this one.
    pub more: Vec<ConfigError>,
}

impl ConfigError {
    /// The most problems one error reports.
    pub const MAX: usize = 5;

    /// One problem of `file`.
    pub fn new(file: &str, location: Option<(usize, usize)>, key: Option<String>, message: String) -> Self {
        Self {
            file: file.to_string(),
            location,
            key,
            message,
            more: Vec::new(),
        }
    }

    fn line(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{}", self.file)?;
        if let Some((l, c)) = self.location {
            write!(f, ":{l}:{c}")?;
        }
        write!(f, ": ")?;
        if let Some(k) = &self.key {
            write!(f, "{k}: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        self.line(f)?;
        for e in &self.more {
            writeln!(f)?;
            e.line(f)?;
        }
        if 1 + self.more.len() >= Self::MAX {
            write!(
                f,
                "\n(at most {} problems are listed at once; there may be more)",
                Self::MAX
            )?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigError {}

/// Errors of the library; `main` turns them into a message and an exit code.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The run file could not be read.
    #[error("{path}: cannot read the run file: {source}")]
    ReadConfig {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The run file is invalid (syntax, unknown key, wrong type, out-of-range value).
    #[error("{0}")]
    Config(#[from] ConfigError),
    /// A command-line flag has a bad value.
    #[error("{flag}: {message}")]
    Flag {
        /// The flag, as typed (`--out`).
        flag: &'static str,
        /// What is wrong and what to do.
        message: String,
    },
    /// The output folder cannot be created or written.
    #[error("--out {path}: {message}")]
    Output {
        /// The folder.
        path: PathBuf,
        /// What is wrong and what to do.
        message: String,
    },
    /// Writing a result file failed after the run started.
    #[error("writing {path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        message: String,
    },
    /// A command that needs a GPU found none that works.
    #[error("{message}")]
    Gpu {
        /// What failed and what to do.
        message: String,
    },
    /// A rollout's start cannot meet the run file's conditions on it.
    #[error("{message}")]
    Infeasible {
        /// Which setting, for which rollout, and what to do.
        message: String,
    },
    /// Reading a dataset failed.
    #[error("{path}: {message}")]
    Dataset {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl Error {
    /// Process exit code: 2 for input the user must fix, 1 for failures while running.
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::ReadConfig { .. }
            | Error::Config(_)
            | Error::Flag { .. }
            | Error::Output { .. }
            | Error::Dataset { .. }
            | Error::Gpu { .. }
            | Error::Infeasible { .. } => 2,
            Error::Write { .. } => 1,
        }
    }
}

/// Result alias of the library.
pub type Result<T> = std::result::Result<T, Error>;
