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

/// How one child stopped.
#[derive(Debug, Clone, Copy)]
pub struct Stopped {
    /// Its exit status (`None` if it could not be reaped).
    pub status: Option<std::process::ExitStatus>,
    /// Whether it outlived the grace period and was SIGKILLed.
    pub killed: bool,
}

/// Stops our own child `child` — the other end of this module: SIGTERM, then SIGKILL if it is still running after `grace`; reaps it.
pub fn terminate(child: &mut std::process::Child, grace: Duration) -> Stopped {
    terminate_all(&mut [child], grace)[0]
}

/// [`terminate`] for several children at once, with one shared grace period.
pub fn terminate_all(children: &mut [&mut std::process::Child], grace: Duration) -> Vec<Stopped> {
    for c in children.iter() {
        // SAFETY: plain kill(2) on our own, not yet reaped, child.
        unsafe {
            libc::kill(c.id() as libc::pid_t, libc::SIGTERM);
        }
    }
    let deadline = std::time::Instant::now() + grace;
    children
        .iter_mut()
        .map(|c| {
            let mut status = c.try_wait().ok().flatten();
            while status.is_none() && std::time::Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(10));
                status = c.try_wait().ok().flatten();
            }
            let killed = status.is_none();
            if killed {
                let _ = c.kill();
                status = c.wait().ok();
            }
            Stopped { status, killed }
        })
        .collect()
}
