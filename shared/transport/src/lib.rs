//! Zero-copy transport for the R3DP pipeline over iceoryx2 0.10 shared memory.
//!
//! One [`Transport`] per process owns the iceoryx2 node of a pipeline [`Namespace`]. From it come typed
//! ports: a [`Publisher<H>`] loans a chunk of shared memory, the caller writes header and payload in
//! place, and `send` hands the chunk over without copying; a [`Subscriber<H>`] reads samples in place,
//! either every sample in order ([`ReadMode::Queue`], with drop counting through sequence gaps) or only
//! the newest ([`ReadMode::Latest`]). Each pub/sub service has a twin event service of the same name,
//! so consumers sleep in the kernel until a sample arrives ([`Subscriber::wait_next`], [`wait_any`]), or
//! busy-poll when latency matters more than a core ([`WaitStrategy::BusyPoll`]).
//!
//! The namespace selects the shared-memory prefix *and* root path, so pipelines and tests that use
//! different namespaces are fully isolated. Dead processes' resources are removed when a [`Transport`]
//! starts. Signals: iceoryx2's own SIGINT/SIGTERM handling is switched off and [`shutdown`] installs
//! ours, which every wait honours within [`shutdown::POLL_SLICE`].
//!
//! Copies: the payload is never copied by this crate except in [`Publisher::send_copy`], which exists
//! for small messages and tests. Building a candle tensor from a received payload copies once (candle
//! owns its storage); that copy belongs to the model code, not here.
//!
//! ```no_run
//! use r3dp_schemas::{ActionChunkHeader, Namespace, Stream};
//! use r3dp_transport::{PortOptions, ReadMode, Transport};
//! let ns = Namespace::new("demo")?;
//! let tp = Transport::new(&ns, "policy")?;
//! let mut publisher = tp.publisher::<ActionChunkHeader>(Stream::Actions, PortOptions::new(8 * 14 * 4))?;
//! let mut loan = publisher.loan(8 * 14 * 4)?;
//! loan.header_mut().horizon = 8;
//! loan.header_mut().action_dim = 14;
//! loan.payload_f32_mut()?.fill(0.0);
//! loan.send()?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![warn(missing_docs)]

pub mod access;
mod block;
mod context;
mod description;
mod error;
pub mod pattern;
mod publisher;
mod shm;
pub mod shutdown;
mod subscriber;
mod wait;

pub use context::{PortOptions, Transport};
pub use description::{WIRE_JSON, wire_description};
pub use error::Error;
pub use publisher::{Loan, Publisher, SendReport};
pub use r3dp_schemas::{Delivery, Namespace, Stream};
pub use subscriber::{ReadMode, Received, Subscriber, SubscriberStats};
pub use wait::{WaitStrategy, Waitable, wait_any};

/// Result with the transport [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
