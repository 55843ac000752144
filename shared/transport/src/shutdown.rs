//! Process-wide shutdown on SIGINT / SIGTERM.
//!
//! iceoryx2's default handler swallows SIGTERM once a node exists (the process would only notice at its
//! next `node.wait()`), so [`crate::Transport`] disables it and this module installs a flag instead.
//! Every blocking wait in this crate sleeps in slices of at most [`POLL_SLICE`] and returns early once
//! the flag is set, so a service loop exits well within a second of the signal.

use std::sync::Arc;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Longest sleep between two looks at the shutdown flag.
pub const POLL_SLICE: Duration = Duration::from_millis(50);

fn flag() -> &'static Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Installs the SIGINT and SIGTERM handlers (idempotent). A second signal after the first terminates
/// the process at once with the conventional status, so a wedged process can still be stopped.
pub fn install() -> Result<(), crate::Error> {
    static INSTALLED: OnceLock<Result<(), String>> = OnceLock::new();
    let r = INSTALLED.get_or_init(|| {
        let f = flag().clone();
        for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
            // Order matters: the conditional-shutdown handler must see the flag *before* this signal
            // sets it, so it only fires on the second signal.
            signal_hook::flag::register_conditional_shutdown(sig, 128 + sig, f.clone())
                .map_err(|e| e.to_string())?;
            signal_hook::flag::register(sig, f.clone()).map_err(|e| e.to_string())?;
        }
        Ok(())
    });
    r.clone()
        .map_err(|e| crate::Error::Signal(std::io::Error::other(e)))
}

/// True once SIGINT or SIGTERM arrived (or [`request`] was called).
pub fn requested() -> bool {
    flag().load(Ordering::Relaxed)
}

/// Asks every loop of this process to stop, as a signal would.
pub fn request() {
    flag().store(true, Ordering::Relaxed);
}
