//! One error type for the library. Every variant names the thing that is wrong and how to fix it,
//! because a user staring at "invalid data" after a two-hour run has nothing to act on.

use std::path::PathBuf;

/// Errors raised by skillrl.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused a file operation.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory involved.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
    /// A dataset file is unreadable or its contents are inconsistent.
    #[error("{path}: {what}; fix: {fix}", path = path.display())]
    Dataset {
        /// The dataset file.
        path: PathBuf,
        /// What is wrong, naming the key where there is one.
        what: String,
        /// What the user can do about it.
        fix: String,
    },
    /// A configuration value or command-line argument is out of range or unknown.
    #[error("{what}; fix: {fix}")]
    Config {
        /// What is wrong, naming the field.
        what: String,
        /// What the user can do about it.
        fix: String,
    },
    /// Training stopped: a loss or gradient became NaN/inf, or a run cannot continue as asked.
    #[error("{what}; fix: {fix}")]
    Training {
        /// What happened, with the step and the values that went bad.
        what: String,
        /// What the user can do about it.
        fix: String,
    },
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }

    /// A problem with the dataset at `path`.
    pub fn dataset(path: impl Into<PathBuf>, what: impl Into<String>, fix: impl Into<String>) -> Self {
        Error::Dataset {
            path: path.into(),
            what: what.into(),
            fix: fix.into(),
        }
    }

    /// Training cannot go on.
    pub fn training(what: impl Into<String>, fix: impl Into<String>) -> Self {
        Error::Training {
            what: what.into(),
            fix: fix.into(),
        }
    }

    /// A bad configuration value.
    pub fn config(what: impl Into<String>, fix: impl Into<String>) -> Self {
        Error::Config {
            what: what.into(),
            fix: fix.into(),
        }
    }
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
