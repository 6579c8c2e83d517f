//! Reading and writing the project's TOML files (configuration, scenarios, calibration files):
//! one error type that names the file, the key and the line, and one deserialiser that finds them.

use std::path::{Path, PathBuf};

/// Why a TOML file (configuration, scenario, calibration file) was refused.
#[derive(Debug, thiserror::Error)]
pub enum TomlFileError {
    #[error("{file}: cannot read: {source}")]
    Read {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: cannot write: {source}")]
    Write {
        file: PathBuf,
        source: std::io::Error,
    },
    #[error("{file}: line {line}: {reason}")]
    Syntax {
        file: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{file}: key `{key}`: {reason}")]
    Invalid {
        file: PathBuf,
        key: String,
        reason: String,
    },
}

/// The text of a TOML file, or an error naming it.
pub fn read_text(file: &Path) -> Result<String, TomlFileError> {
    std::fs::read_to_string(file).map_err(|source| TomlFileError::Read {
        file: file.into(),
        source,
    })
}

/// Deserialises TOML text into `T`; errors name `file`, the key path and the line.
pub fn parse_toml<T: serde::de::DeserializeOwned>(
    text: &str,
    file: &Path,
) -> Result<T, TomlFileError> {
    serde_path_to_error::deserialize(toml::Deserializer::new(text)).map_err(|e| {
        let key = e.path().to_string();
        let inner = e.into_inner();
        let line = inner.span().map_or(0, |s| {
            text[..s.start.min(text.len())].lines().count().max(1)
        });
        if key.is_empty() || key == "." {
            TomlFileError::Syntax {
                file: file.into(),
                line,
                reason: inner.message().to_string(),
            }
        } else {
            TomlFileError::Invalid {
                file: file.into(),
                key,
                reason: format!("{} (line {line})", inner.message()),
            }
        }
    })
}
