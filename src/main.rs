//! The `freehand` binary: parses the command line, loads the configuration, sets up logging and
//! dispatches to `cli/<group>.rs`.

mod cli;

use clap::Parser;
use freehand::config::Config;

fn main() {
    let cli = cli::Cli::parse();
    let config = match &cli.config {
        Some(path) => Config::load(path),
        None => Ok(Config::default()),
    };
    let config = match config {
        Ok(c) => c,
        Err(e) => {
            eprintln!("freehand: {e}");
            std::process::exit(2);
        }
    };
    freehand::logging::init(cli.command.log_level(&config, cli.config.is_some()));
    if let Err(e) = cli.command.run(&config) {
        eprintln!("freehand: {}", error_chain(&e));
        std::process::exit(1);
    }
}

/// The error and its causes, joined by ": ", each cause said once: the project's errors name
/// the file or port and include their cause in their own message ("{file}: {source}").
fn error_chain(e: &anyhow::Error) -> String {
    let mut text = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !text.ends_with(&cause) {
            text.push_str(": ");
            text.push_str(&cause);
        }
    }
    text
}

#[cfg(test)]
mod tests {
    #[test]
    fn each_cause_is_said_once() {
        // The project's errors say their cause in their own message and expose it as source.
        let e = anyhow::Error::from(freehand::capture::CaptureError::Io {
            file: "/tmp/r.cap".into(),
            source: std::io::Error::other("File too large (os error 27)"),
        })
        .context("finishing /tmp/r.cap");
        assert_eq!(
            super::error_chain(&e),
            "finishing /tmp/r.cap: /tmp/r.cap: File too large (os error 27)"
        );
    }
}
