//! Errors of the transport, each naming the service it concerns.

use r3dp_schemas::SchemaError;

type Source = Box<dyn std::error::Error + Send + Sync>;

/// A transport failure. iceoryx2's error enums carry no context, so every variant adds the service
/// (or namespace) and what was being done.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The namespace could not be turned into an iceoryx2 configuration or node.
    #[error("transport for namespace {namespace:?}: {what}")]
    Setup {
        /// Pipeline namespace.
        namespace: String,
        /// What failed.
        what: String,
        /// iceoryx2's error, if any.
        #[source]
        source: Option<Source>,
    },
    /// A service or port could not be opened or created.
    #[error("service {service:?}: cannot {what}")]
    Open {
        /// iceoryx2 service name.
        service: String,
        /// What was attempted.
        what: &'static str,
        /// iceoryx2's error.
        #[source]
        source: Source,
    },
    /// The service exists with another header type or schema version than this process speaks.
    #[error(
        "service {service:?} carries header type {found:?} ({found_size} B), but this process expects \
         {expected:?} ({expected_size} B): mismatched header type or schema version"
    )]
    HeaderMismatch {
        /// iceoryx2 service name.
        service: String,
        /// Our header's type name.
        expected: String,
        /// Our header's size.
        expected_size: usize,
        /// The service's header type name.
        found: String,
        /// The service's header size.
        found_size: usize,
    },
    /// `/dev/shm` has no room for a new publisher's segment (see the `shm` module: without the
    /// reservation this would have been a SIGBUS at the first chunk written past the room).
    #[error(
        "service {service:?}: /dev/shm is too small for this stream: its shared-memory segment \
         needs {:.1} MiB and {:.1} MiB are free (segment {segment}). Give /dev/shm more room (e.g. \
         `docker run --shm-size=256m`, or remount it larger) or run smaller frames",
        mib(.needed), mib(.free)
    )]
    ShmTooSmall {
        /// iceoryx2 service name.
        service: String,
        /// The segment's file.
        segment: String,
        /// Bytes the segment needs.
        needed: u64,
        /// Bytes free in `/dev/shm` before the reservation.
        free: u64,
        /// What `posix_fallocate` said.
        #[source]
        source: std::io::Error,
    },
    /// A loan asked for more bytes than the publisher was created for.
    #[error("service {service:?}: loan of {requested} bytes exceeds the port's maximum of {max}")]
    LoanTooLarge {
        /// iceoryx2 service name.
        service: String,
        /// Bytes asked for.
        requested: usize,
        /// Bytes the port was created for.
        max: usize,
    },
    /// Loan, send, receive or wait failed inside iceoryx2.
    #[error("service {service:?}: {what} failed")]
    Io {
        /// iceoryx2 service name.
        service: String,
        /// The operation.
        what: &'static str,
        /// iceoryx2's error.
        #[source]
        source: Source,
    },
    /// A received sample's header is invalid or its payload shorter than the header claims. The
    /// sample was dropped and counted in [`crate::SubscriberStats::rejected`].
    #[error("service {service:?}: rejected sample seq {seq}")]
    BadSample {
        /// iceoryx2 service name.
        service: String,
        /// The sample's sequence number.
        seq: u64,
        /// What is wrong with it.
        #[source]
        source: SchemaError,
    },
    /// The payload cannot be viewed as `f32` (length not a multiple of 4).
    #[error("service {service:?}: payload of {len} bytes is not a whole number of f32")]
    NotF32 {
        /// iceoryx2 service name.
        service: String,
        /// Payload length.
        len: usize,
    },
    /// A lossless send was abandoned because shutdown was requested while a subscriber was full.
    /// Not a failure of the process: it is on its way out.
    #[error("service {service:?}: send abandoned, shutdown requested")]
    Interrupted {
        /// iceoryx2 service name.
        service: String,
    },
    /// Installing the signal handlers failed.
    #[error("cannot install SIGINT/SIGTERM handlers")]
    Signal(#[source] std::io::Error),
}

fn mib(bytes: &u64) -> f64 {
    *bytes as f64 / (1u64 << 20) as f64
}

impl Error {
    pub(crate) fn io(
        service: &str,
        what: &'static str,
        e: impl std::error::Error + Send + Sync + 'static,
    ) -> Self {
        Error::Io {
            service: service.to_owned(),
            what,
            source: Box::new(e),
        }
    }
}
