//! Typed subscriber: in-order queue reads with drop counting, or latest-value reads.

use crate::block::{BLOCK, Block};
use crate::{Delivery, Error, Result, WaitStrategy, shutdown};
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use r3dp_schemas::WireHeader;
use std::rc::Rc;
use std::time::{Duration, Instant};

/// How a subscriber reads its buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadMode {
    /// Every sample in order. Samples the publisher overwrote before we read them are counted in
    /// [`SubscriberStats::dropped`]; a consumer that must see every frame uses this.
    Queue,
    /// Only the newest sample: each read drains the buffer and keeps the last. Skipped samples are
    /// counted in [`SubscriberStats::superseded`], not as drops.
    Latest,
}

/// Counters of one subscriber. Over a stream, `sent = received + dropped + superseded + rejected`
/// per publisher (for samples sent after the subscriber connected).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SubscriberStats {
    /// Samples handed to the caller.
    pub received: u64,
    /// Samples lost to overflow (sequence gaps in [`ReadMode::Queue`]).
    pub dropped: u64,
    /// Samples skipped on purpose in [`ReadMode::Latest`].
    pub superseded: u64,
    /// Samples rejected as malformed.
    pub rejected: u64,
    /// Times a new publisher took over the stream (e.g. after a restart).
    pub publisher_changes: u64,
    /// Samples [`Subscriber::wait_next`] returned after spinning for them (busy-poll, or the
    /// window of [`WaitStrategy::Predict`]) — how often the spin, not the event, caught one.
    pub caught_spinning: u64,
    /// Samples [`Subscriber::wait_next`] returned after sleeping on the event.
    pub caught_sleeping: u64,
}

/// How one wait of [`Subscriber::wait_next`] was spent (for [`SubscriberStats`]).
#[derive(Clone, Copy)]
enum Waited {
    Spinning,
    Sleeping,
}

/// A received sample, read in place from shared memory. Holding it holds one of the subscriber's
/// two borrow slots; drop it before reading the next-but-one.
pub struct Received<H: WireHeader> {
    sample: Sample<ipc::Service, [Block], H>,
    payload_len: usize,
    service: Rc<str>,
}

impl<H: WireHeader> Received<H> {
    /// The header.
    pub fn header(&self) -> &H {
        self.sample.user_header()
    }

    /// The payload bytes the publisher filled.
    pub fn payload(&self) -> &[u8] {
        &bytemuck::cast_slice(self.sample.payload())[..self.payload_len]
    }

    /// The payload as `f32`, in place (no copy: the service aligns payloads to 64 bytes).
    pub fn payload_f32(&self) -> Result<&[f32]> {
        bytemuck::try_cast_slice(self.payload()).map_err(|_| Error::NotF32 {
            service: self.service.to_string(),
            len: self.payload().len(),
        })
    }

    /// The sample's sequence number.
    pub fn seq(&self) -> u64 {
        self.header().meta().seq
    }
}

/// A subscriber of `H`-headed byte payloads on one stream.
pub struct Subscriber<H: WireHeader> {
    service: Rc<str>,
    port: IoxSubscriber<ipc::Service, [Block], H>,
    listener: Listener<ipc::Service>,
    mode: ReadMode,
    strategy: WaitStrategy,
    stats: SubscriberStats,
    last: Option<(u128, u64)>,
    /// When `wait_next` last returned a sample, and the mean interval between those returns
    /// ([`WaitStrategy::Predict`]).
    arrived: Option<Instant>,
    interval: Option<Duration>,
    _pubsub: publish_subscribe::PortFactory<ipc::Service, [Block], H>,
    _event: event::PortFactory<ipc::Service>,
}

impl<H: WireHeader> Subscriber<H> {
    pub(crate) fn create(
        service: String,
        pubsub: publish_subscribe::PortFactory<ipc::Service, [Block], H>,
        event: event::PortFactory<ipc::Service>,
        delivery: Delivery,
        mode: ReadMode,
    ) -> Result<Self> {
        let (buffer, _, _) = crate::context::qos(delivery);
        let port = pubsub
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(|e| Error::Open {
                service: service.clone(),
                what: "create a subscriber",
                source: Box::new(e),
            })?;
        let listener = event.listener_builder().create().map_err(|e| Error::Open {
            service: service.clone(),
            what: "create a listener",
            source: Box::new(e),
        })?;
        Ok(Self {
            service: service.into(),
            port,
            listener,
            mode,
            strategy: WaitStrategy::Event,
            stats: SubscriberStats::default(),
            last: None,
            arrived: None,
            interval: None,
            _pubsub: pubsub,
            _event: event,
        })
    }

    /// Chooses how [`Subscriber::wait_next`] waits. Default: [`WaitStrategy::Event`].
    pub fn set_wait_strategy(&mut self, strategy: WaitStrategy) {
        self.strategy = strategy;
    }

    /// The iceoryx2 service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// The counters so far.
    pub fn stats(&self) -> SubscriberStats {
        self.stats
    }

    pub(crate) fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }

    /// True if a sample is waiting.
    pub fn has_pending(&self) -> bool {
        self.port.has_samples().unwrap_or(false)
    }

    fn receive_raw(&self) -> Result<Option<Sample<ipc::Service, [Block], H>>> {
        self.port
            .receive()
            .map_err(|e| Error::io(&self.service, "receive", e))
    }

    /// Validates a sample and updates the sequence bookkeeping.
    fn accept(&mut self, sample: Sample<ipc::Service, [Block], H>) -> Result<Received<H>> {
        let meta = *sample.user_header().meta();
        let chunk_bytes = sample.payload().len() * BLOCK;
        let checked = sample
            .user_header()
            .validate_with_payload(chunk_bytes)
            .and_then(|()| {
                // A header claiming more than the chunk holds would make `payload()` read past it.
                (meta.payload_bytes as usize <= chunk_bytes)
                    .then_some(())
                    .ok_or(r3dp_schemas::SchemaError::PayloadSize {
                        header: H::NAME,
                        expected: meta.payload_bytes as usize,
                        actual: chunk_bytes,
                    })
            });
        if let Err(source) = checked {
            self.stats.rejected += 1;
            tracing::warn!(service = %self.service, seq = meta.seq, error = %source, "rejected sample");
            return Err(Error::BadSample {
                service: self.service.to_string(),
                seq: meta.seq,
                source,
            });
        }
        let publisher = sample.header().publisher_id().value();
        match self.last {
            Some((p, last)) if p == publisher && meta.seq > last + 1 => {
                let gap = meta.seq - last - 1;
                match self.mode {
                    ReadMode::Queue => self.stats.dropped += gap,
                    ReadMode::Latest => self.stats.superseded += gap,
                }
            }
            Some((p, _)) if p != publisher => self.stats.publisher_changes += 1,
            _ => {}
        }
        self.last = Some((publisher, meta.seq));
        self.stats.received += 1;
        Ok(Received {
            payload_len: meta.payload_bytes as usize,
            sample,
            service: self.service.clone(),
        })
    }

    /// The next sample without blocking: the oldest unread one ([`ReadMode::Queue`]) or the newest
    /// ([`ReadMode::Latest`]). A malformed sample gives [`Error::BadSample`]; the next call goes on.
    pub fn try_next(&mut self) -> Result<Option<Received<H>>> {
        match self.mode {
            ReadMode::Queue => match self.receive_raw()? {
                Some(s) => self.accept(s).map(Some),
                None => Ok(None),
            },
            ReadMode::Latest => {
                let mut newest = None;
                while let Some(s) = self.receive_raw()? {
                    if newest.is_some() {
                        self.stats.superseded += 1;
                    }
                    newest = Some(s);
                }
                newest.map(|s| self.accept(s)).transpose()
            }
        }
    }

    /// Waits up to `timeout` for the next sample. Returns `Ok(None)` on timeout or shutdown request.
    pub fn wait_next(&mut self, timeout: Duration) -> Result<Option<Received<H>>> {
        let deadline = Instant::now() + timeout;
        // How this call's last wait was spent (none yet: the sample was there at once).
        let mut last = None;
        loop {
            if let Some(r) = self.try_next()? {
                match last {
                    Some(Waited::Spinning) => self.stats.caught_spinning += 1,
                    Some(Waited::Sleeping) => self.stats.caught_sleeping += 1,
                    None => {}
                }
                let now = Instant::now();
                if let Some(prev) = self.arrived {
                    let gap = now - prev;
                    // A gap far off the mean (a pause, a restart, a queued burst) starts it over.
                    self.interval = match self.interval {
                        Some(i) if gap > i * 3 || gap * 3 < i => None,
                        i => Some(i.map_or(gap, |i| (i * 7 + gap) / 8)),
                    };
                }
                self.arrived = Some(now);
                return Ok(Some(r));
            }
            let now = Instant::now();
            if shutdown::requested() || now >= deadline {
                return Ok(None);
            }
            let slice = (deadline - now).min(shutdown::POLL_SLICE);
            let due = self.arrived.zip(self.interval).map(|(a, i)| a + i);
            last = Some(match (self.strategy, due) {
                (WaitStrategy::BusyPoll, _) => {
                    self.spin(now + slice);
                    Waited::Spinning
                }
                (WaitStrategy::Predict { margin }, Some(due)) if now + margin < due => {
                    // Asleep until just before the sample is due, or its event if it is early.
                    self.sleep_precise((due - margin - now).min(slice));
                    Waited::Sleeping
                }
                (WaitStrategy::Predict { margin }, Some(due)) if now < due + margin => {
                    self.spin((due + margin).min(now + slice));
                    Waited::Spinning
                }
                _ => {
                    self.sleep(slice)?;
                    Waited::Sleeping
                }
            });
        }
    }

    /// Sleeps on the publisher's event for up to `d`.
    fn sleep(&self, d: Duration) -> Result<()> {
        match self.listener.timed_wait(|_| {}, d) {
            // A signal interrupted the wait: the caller loops, and its shutdown check decides.
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(e) => Err(Error::io(&self.service, "wait", e)),
        }
    }

    /// Sleeps until the publisher's event or for `d`, whichever is first, on a high-resolution
    /// timer (`ppoll`), then drains the event. Not [`Listener::timed_wait`]: that is a socket
    /// receive timeout, which the kernel rounds up to its tick (4 ms at HZ = 250) — a
    /// [`WaitStrategy::Predict`] sleep then never ended before the sample's event, so its spin
    /// window was never reached (measured: 0 % of samples caught spinning).
    fn sleep_precise(&self, d: Duration) {
        // SAFETY: the descriptor is the listener's, open while `self` lives; ppoll only polls it.
        let fd = unsafe { self.listener.file_descriptor().native_handle() };
        let mut p = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: d.as_secs() as libc::time_t,
            tv_nsec: d.subsec_nanos() as libc::c_long,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask. An interrupted or failed
        // poll only ends the sleep early; the caller loops.
        unsafe { libc::ppoll(&mut p, 1, &ts, std::ptr::null()) };
        let _ = self.listener.try_wait(|_| {});
    }

    /// Spins on the buffer until a sample is there or `until`.
    fn spin(&self, until: Instant) {
        while !self.has_pending() && Instant::now() < until {
            std::hint::spin_loop();
        }
        // Keep the listener's queue from filling while we do not sleep on it.
        let _ = self.listener.try_wait(|_| {});
    }
}
