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

/// `Ok` when every named count is positive, else the config error for the first that is 0:
/// "`{what}` `{name}` is 0", with `defaults` (where to find good values) in the fix.
pub fn require_positive<T: Copy + Default + PartialEq>(what: &str, counts: &[(&str, T)], defaults: &str) -> Result<()> {
    match counts.iter().find(|(_, v)| *v == T::default()) {
        Some((name, _)) => Err(Error::config(
            format!("{what} `{name}` is 0"),
            format!("set `{name}` to a positive value ({defaults})"),
        )),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn require_positive_names_the_first_zero_count_and_the_defaults() {
        assert!(require_positive("CEM", &[("population", 1usize), ("depth", 2)], "defaults: …").is_ok());
        let err = require_positive(
            "CEM",
            &[("population", 5u64), ("iterations", 0), ("depth", 0)],
            "defaults: iterations 10",
        )
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("CEM `iterations` is 0") && err.contains("(defaults: iterations 10)"),
            "{err}"
        );
    }
}
