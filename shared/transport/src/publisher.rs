//! Typed zero-copy publisher: loan → write in place → send.

use crate::block::{Block, blocks_for};
use crate::{Delivery, Error, Result, shutdown};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::{Publisher as IoxPublisher, PublisherCreateError};
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use r3dp_schemas::{SCHEMA_VERSION, WireHeader, clock};

/// A publisher of `H`-headed byte payloads on one stream.
pub struct Publisher<H: WireHeader> {
    service: String,
    port: IoxPublisher<ipc::Service, [Block], H>,
    notifier: Notifier<ipc::Service>,
    max_payload_bytes: usize,
    seq: u64,
    lossless: bool,
    unreached: u64,
    // Ports keep their service alive; the factory also answers `subscriber_count`.
    pubsub: publish_subscribe::PortFactory<ipc::Service, [Block], H>,
    _event: event::PortFactory<ipc::Service>,
}

/// Chunks a publisher may hold loaned at once.
pub(crate) const MAX_LOANED: usize = 2;

/// How long [`Publisher::wait_for_subscribers`] gives subscribers to connect: three poll slices.
const CONNECT_GRACE: std::time::Duration = std::time::Duration::from_millis(150);

/// What one `send` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SendReport {
    /// Sequence number stamped into the header.
    pub seq: u64,
    /// Subscribers the sample reached.
    pub subscribers: usize,
}

/// A loaned shared-memory chunk: write the header and payload, then [`Loan::send`].
/// Dropping it without sending returns the chunk.
pub struct Loan<'a, H: WireHeader> {
    sample: SampleMut<ipc::Service, [Block], H>,
    /// Payload bytes asked for (the chunk holds them rounded up to whole blocks).
    len: usize,
    publisher: &'a mut Publisher<H>,
}

/// Lossless streams wait for a full subscriber, but never past a shutdown request: then the sample is
/// discarded for that subscriber and `send` fails, so the process can exit.
fn lossless_backpressure(info: &BackpressureInfo) -> BackpressureAction {
    if shutdown::requested() {
        return BackpressureAction::DiscardDataAndFail;
    }
    if info.retries > 1_000 {
        std::thread::sleep(std::time::Duration::from_micros(50));
    } else {
        std::thread::yield_now();
    }
    BackpressureAction::Retry
}

impl<H: WireHeader> Publisher<H> {
    pub(crate) fn create(
        service: String,
        pubsub: publish_subscribe::PortFactory<ipc::Service, [Block], H>,
        event: event::PortFactory<ipc::Service>,
        delivery: Delivery,
        max_payload_bytes: usize,
        cleanup_dead_nodes: impl Fn(),
    ) -> Result<Self> {
        let build = || {
            let b = pubsub
                .publisher_builder()
                .initial_max_slice_len(blocks_for(max_payload_bytes).max(1))
                .allocation_strategy(AllocationStrategy::Static)
                .max_loaned_samples(MAX_LOANED);
            match delivery {
                Delivery::Lossless { .. } => b
                    .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                    .set_backpressure_handler(lossless_backpressure)
                    .create(),
                _ => b.create(),
            }
        };
        let port = match build() {
            // A crashed predecessor may still hold the single publisher slot until its node is
            // cleaned; clean and try once more.
            Err(PublisherCreateError::ExceedsMaxSupportedPublishers) => {
                cleanup_dead_nodes();
                build()
            }
            r => r,
        }
        .map_err(|e| Error::Open {
            service: service.clone(),
            what: "create a publisher",
            source: Box::new(e),
        })?;
        let notifier = event.notifier_builder().create().map_err(|e| Error::Open {
            service: service.clone(),
            what: "create a notifier",
            source: Box::new(e),
        })?;
        // A subscriber that was waiting for us connects now rather than at our first send.
        let _ = port.update_connections();
        Ok(Self {
            service,
            port,
            notifier,
            max_payload_bytes,
            seq: 0,
            lossless: matches!(delivery, Delivery::Lossless { .. }),
            unreached: 0,
            pubsub,
            _event: event,
        })
    }

    /// The iceoryx2 service name.
    pub fn service(&self) -> &str {
        &self.service
    }

    /// Loans a chunk for `payload_bytes` bytes. The header starts zeroed; the payload holds whatever
    /// the chunk held before (write all of it).
    pub fn loan(&mut self, payload_bytes: usize) -> Result<Loan<'_, H>> {
        if payload_bytes > self.max_payload_bytes {
            return Err(Error::LoanTooLarge {
                service: self.service.clone(),
                requested: payload_bytes,
                max: self.max_payload_bytes,
            });
        }
        let uninit = self
            .port
            .loan_slice_uninit(blocks_for(payload_bytes))
            .map_err(|e| Error::io(&self.service, "loan", e))?;
        // SAFETY: the chunk lies in a mapped shared-memory segment, whose bytes are always initialised
        // (zero-filled by the kernel on first touch, an earlier payload afterwards), and every bit
        // pattern is a valid `Block`. Skipping the zero-fill is what keeps a 4 MiB loan free.
        let sample = unsafe { uninit.assume_init() };
        Ok(Loan {
            sample,
            len: payload_bytes,
            publisher: self,
        })
    }

    /// Sends `header` with a *copy* of `payload`. For small messages and tests; large producers should
    /// write into a [`Loan`] directly.
    pub fn send_copy(&mut self, header: H, payload: &[u8]) -> Result<SendReport> {
        let mut loan = self.loan(payload.len())?;
        *loan.header_mut() = header;
        loan.payload_mut().copy_from_slice(payload);
        loan.send()
    }

    /// Lossless samples that missed a subscriber which existed but had not connected yet.
    pub fn unreached(&self) -> u64 {
        self.unreached
    }

    /// Subscribers the service has now (connected or about to be).
    pub fn subscriber_count(&self) -> usize {
        self.pubsub.dynamic_config().number_of_subscribers()
    }

    /// Waits until the service has at least `n` subscribers and they have had time to connect to this
    /// publisher, `timeout` passes, or shutdown is requested; returns whether there are `n`.
    ///
    /// Why the grace period: iceoryx2 connects a subscriber to a new publisher inside the subscriber's
    /// next `receive`, and until then a full buffer *discards* even on a lossless stream. Our
    /// subscribers are woken by the publisher's creation event and poll at least every
    /// [`shutdown::POLL_SLICE`] while waiting, so they connect within that time.
    pub fn wait_for_subscribers(&self, n: usize, timeout: std::time::Duration) -> Result<bool> {
        let deadline = std::time::Instant::now() + timeout;
        while self.subscriber_count() < n {
            if shutdown::requested() || std::time::Instant::now() >= deadline {
                return Ok(false);
            }
            std::thread::sleep(std::time::Duration::from_millis(1));
        }
        self.update_connections()?;
        std::thread::sleep(CONNECT_GRACE);
        Ok(true)
    }

    /// Connects subscribers that joined since the last send, and delivers them the history sample.
    /// Slow publishers (key frames) call this periodically: a late joiner otherwise waits for the
    /// next send.
    pub fn update_connections(&self) -> Result<()> {
        self.port
            .update_connections()
            .map_err(|e| Error::io(&self.service, "update connections", e))
    }
}

impl<H: WireHeader> Loan<'_, H> {
    /// The header, to fill in. [`Loan::send`] overwrites `meta`.
    pub fn header_mut(&mut self) -> &mut H {
        self.sample.user_header_mut()
    }

    /// The payload bytes, in shared memory.
    pub fn payload_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut(self.sample.payload_mut())[..self.len]
    }

    /// The payload as `f32`, in place (the service aligns payloads to 64 bytes). Fails if the loan's
    /// length is not a multiple of 4.
    pub fn payload_f32_mut(&mut self) -> Result<&mut [f32]> {
        let (len, service) = (self.len, self.publisher.service.clone());
        bytemuck::try_cast_slice_mut(self.payload_mut()).map_err(|_| Error::NotF32 { service, len })
    }

    /// Stamps `meta` (schema version, sequence number, payload size, send time), sends, and wakes
    /// the waiting subscribers.
    pub fn send(mut self) -> Result<SendReport> {
        let seq = self.publisher.seq;
        let payload_bytes = self.len as u64;
        *self.sample.user_header_mut().meta_mut() = r3dp_schemas::MsgMeta {
            schema_version: SCHEMA_VERSION,
            header_bytes: size_of::<H>() as u32,
            seq,
            payload_bytes,
            t_send_ns: clock::monotonic_ns(),
        };
        let service = &self.publisher.service;
        let subscribers = self.sample.send().map_err(|e| {
            // `lossless_backpressure` fails the send only once shutdown is requested.
            if shutdown::requested() {
                Error::Interrupted {
                    service: service.clone(),
                }
            } else {
                Error::io(service, "send", e)
            }
        })?;
        self.publisher.seq += 1;
        if self.publisher.lossless && subscribers < self.publisher.subscriber_count() {
            // iceoryx2 discards for a subscriber that exists but has not connected yet.
            self.publisher.unreached += 1;
            tracing::warn!(
                service = %self.publisher.service,
                seq,
                reached = subscribers,
                subscribers = self.publisher.subscriber_count(),
                "lossless sample did not reach every subscriber (not yet connected)"
            );
        }
        // A failed wake-up only delays a waiting subscriber until its next poll slice.
        if let Err(e) = self.publisher.notifier.notify() {
            tracing::debug!(service = %self.publisher.service, error = ?e, "notify failed");
        }
        Ok(SendReport { seq, subscribers })
    }
}
