//! Logging set-up: tracing to stderr (stdout carries data), filter from `RUST_LOG` when set,
//! else from the configuration. Colours only on a terminal: the journal and log files get plain
//! text.

use std::io::IsTerminal;
use tracing_subscriber::EnvFilter;

/// Installs the global subscriber. `level` is a tracing filter ("info", "freehand=debug", …).
pub fn init(level: &str) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(level));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}
