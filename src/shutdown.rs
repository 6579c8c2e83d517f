//! One way to stop every long-running command: a cancellation token that SIGINT or SIGTERM, a
//! time limit or the program itself triggers. Loops on threads poll [`Shutdown::flag`]; async
//! code awaits [`Shutdown::receiver`] (the MT9-B driver takes it as is).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;

/// A cancellation token; clones share it.
#[derive(Clone)]
pub struct Shutdown {
    inner: Arc<Inner>,
}

struct Inner {
    flag: AtomicBool,
    notify: watch::Sender<bool>,
}

impl Default for Shutdown {
    fn default() -> Self {
        Shutdown::new()
    }
}

impl Shutdown {
    /// A token nothing has triggered yet.
    pub fn new() -> Shutdown {
        Shutdown {
            inner: Arc::new(Inner {
                flag: AtomicBool::new(false),
                notify: watch::channel(false).0,
            }),
        }
    }

    /// A token that SIGINT (Ctrl-C) and SIGTERM (systemd's stop) trigger.
    pub fn on_signals() -> std::io::Result<Shutdown> {
        let shutdown = Shutdown::new();
        let mut signals = signal_hook::iterator::Signals::new([
            signal_hook::consts::SIGINT,
            signal_hook::consts::SIGTERM,
        ])?;
        let token = shutdown.clone();
        std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                if let Some(signal) = signals.forever().next() {
                    tracing::info!(signal, "stopping on a signal");
                    token.trigger();
                }
            })?;
        Ok(shutdown)
    }

    /// Also triggers `limit` from now (when given).
    pub fn with_limit(self, limit: Option<Duration>) -> std::io::Result<Shutdown> {
        if let Some(limit) = limit {
            let token = self.clone();
            std::thread::Builder::new()
                .name("time-limit".into())
                .spawn(move || {
                    std::thread::sleep(limit);
                    token.trigger();
                })?;
        }
        Ok(self)
    }

    pub fn trigger(&self) {
        self.inner.flag.store(true, Ordering::SeqCst);
        self.inner.notify.send_replace(true);
    }

    pub fn is_triggered(&self) -> bool {
        self.inner.flag.load(Ordering::SeqCst)
    }

    /// The flag, for loops that poll it.
    pub fn flag(&self) -> &AtomicBool {
        &self.inner.flag
    }

    /// A receiver that turns true when the token is triggered.
    pub fn receiver(&self) -> watch::Receiver<bool> {
        self.inner.notify.subscribe()
    }

    /// Waits (blocking the thread) until the token is triggered.
    pub fn wait(&self) {
        while !self.is_triggered() {
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trigger_reaches_the_flag_and_every_receiver() {
        let s = Shutdown::new();
        let rx = s.receiver();
        let clone = s.clone();
        assert!(!s.is_triggered() && !*rx.borrow());
        clone.trigger();
        assert!(s.is_triggered() && s.flag().load(Ordering::SeqCst));
        assert!(*rx.borrow() && *s.receiver().borrow());
    }

    #[test]
    fn a_time_limit_triggers() {
        let s = Shutdown::new()
            .with_limit(Some(Duration::from_millis(10)))
            .unwrap();
        s.wait();
        assert!(s.is_triggered());
    }
}
