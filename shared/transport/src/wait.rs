//! Waiting on several subscribers at once (iceoryx2 WaitSet over their event listeners).

use crate::{Error, Result, Subscriber, shutdown};
use iceoryx2::prelude::*;
use r3dp_schemas::WireHeader;
use std::time::{Duration, Instant};

/// How a consumer waits for its next sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WaitStrategy {
    /// Sleep in the kernel until the publisher's event arrives (≈ 50 µs wake-up on this VM, no CPU).
    #[default]
    Event,
    /// Spin on `receive` (µs latency, one core at 100 %).
    BusyPoll,
    /// For periodic streams: sleep on the event, with a high-resolution timeout, until `margin`
    /// before the next sample is due (the mean interval of the samples this subscriber waited
    /// for, an 1/8 exponential average), spin until `margin` past it, then sleep on the event
    /// again. Busy-poll latency for samples that come on time at a CPU cost of about
    /// `2 · margin / period`; an early, late or irregular sample costs one event wake-up. Event
    /// wake-ups until two samples have given an interval.
    Predict {
        /// How early to start spinning, and how long past the due time to keep on.
        margin: Duration,
    },
}

/// Something a [`wait_any`] can watch: a subscriber of any header type.
pub trait Waitable {
    /// True if a sample is waiting.
    fn has_pending(&self) -> bool;
    #[doc(hidden)]
    fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service>;
}

impl<H: WireHeader> Waitable for Subscriber<H> {
    fn has_pending(&self) -> bool {
        Subscriber::has_pending(self)
    }
    fn listener(&self) -> &iceoryx2::port::listener::Listener<ipc::Service> {
        Subscriber::listener(self)
    }
}

/// Blocks until one of `subs` has a sample, `timeout` passes, or shutdown is requested. Returns
/// whether a sample is waiting. Uses one WaitSet over the subscribers' listeners.
pub fn wait_any(subs: &[&dyn Waitable], timeout: Duration) -> Result<bool> {
    let deadline = Instant::now() + timeout;
    let ws = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| Error::io("<waitset>", "create waitset", e))?;
    // The guards keep the attachments alive for the whole wait.
    let mut guards = Vec::with_capacity(subs.len());
    for s in subs {
        guards.push(
            ws.attach_notification(s.listener())
                .map_err(|e| Error::io("<waitset>", "attach listener", e))?,
        );
    }
    loop {
        if subs.iter().any(|s| s.has_pending()) {
            return Ok(true);
        }
        let now = Instant::now();
        if shutdown::requested() || now >= deadline {
            return Ok(false);
        }
        let slice = (deadline - now).min(shutdown::POLL_SLICE);
        ws.wait_and_process_once_with_timeout(
            |_| {
                // Drain every listener: which one fired does not matter, `has_pending` decides.
                for s in subs {
                    let _ = s.listener().try_wait(|_| {});
                }
                CallbackProgression::Continue
            },
            slice,
        )
        .map_err(|e| Error::io("<waitset>", "wait", e))?;
    }
}
