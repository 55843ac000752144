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
