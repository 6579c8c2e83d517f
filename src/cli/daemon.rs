//! `freehand run`: the daemon (systemd: systemd/freehand.service), stopped by SIGINT or SIGTERM.

use freehand::config::Config;
use freehand::shutdown::Shutdown;

pub fn run(config: &Config) -> anyhow::Result<()> {
    let shutdown = Shutdown::on_signals()?;
    freehand::daemon::run(config, &shutdown)?;
    Ok(())
}
