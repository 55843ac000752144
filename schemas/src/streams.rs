//! Stream (service) names and their delivery semantics, in one place.
//!
//! A stream's iceoryx2 service name is `r3dp/<namespace>/<stream>`. The namespace also selects the
//! shared-memory prefix and root path (see the transport crate), so two pipelines — or two tests — with
//! different namespaces never see each other.

use crate::SchemaError;
use std::sync::atomic::{AtomicU64, Ordering};

/// Longest namespace. The namespace becomes part of iceoryx2's root path, and iceoryx2 puts its event
/// sockets there: a Unix socket path has at most 107 bytes, of which the socket name takes up to 45.
pub const MAX_NAMESPACE_LEN: usize = 32;

/// A validated pipeline namespace: 1–32 characters of `[a-z0-9_-]`, starting with a letter or digit.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Namespace(String);

impl Namespace {
    /// Validates `name`.
    pub fn new(name: &str) -> Result<Self, SchemaError> {
        let bad = |why| {
            Err(SchemaError::Name {
                name: name.to_owned(),
                why,
            })
        };
        if name.is_empty() || name.len() > MAX_NAMESPACE_LEN {
            return bad("a namespace has 1 to 32 characters");
        }
        if !name
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
        {
            return bad("a namespace uses only a-z, 0-9, '_' and '-'");
        }
        if !name.as_bytes()[0].is_ascii_alphanumeric() {
            return bad("a namespace starts with a letter or digit");
        }
        Ok(Self(name.to_owned()))
    }

    /// A namespace no other live process uses: `<tag>-<pid>-<counter>-<time>`, for tests and ad-hoc runs.
    /// `tag` is shortened to 8 characters and lower-cased to fit [`MAX_NAMESPACE_LEN`].
    pub fn unique(tag: &str) -> Self {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let t = (crate::clock::monotonic_ns() / 1_000) % 1_000_000;
        let tag: String = tag
            .chars()
            .map(|c| c.to_ascii_lowercase())
            .filter(|c| c.is_ascii_alphanumeric() || *c == '-')
            .take(8)
            .collect();
        let tag = if tag.is_empty() { "t".to_owned() } else { tag };
        Self(format!("{tag}-{}-{n}-{t}", std::process::id()))
    }

    /// The namespace text.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The iceoryx2 service name of `stream` in this namespace.
    pub fn service_name(&self, stream: Stream) -> String {
        format!("r3dp/{}/{}", self.0, stream.as_str())
    }
}

impl core::fmt::Display for Namespace {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The edges of the pipeline graph (`design.md` §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stream {
    /// camera → slow-encoder, fast-encoder, fuser: [`crate::FrameHeader`] + pixels + proprio.
    Frames,
    /// slow-encoder → fast-encoder: S3DF, [`crate::TensorHeader`].
    S3df,
    /// fast-encoder → fuser: R3DF, [`crate::TensorHeader`].
    R3df,
    /// fuser → policy: fused embedding, [`crate::TensorHeader`].
    Fused,
    /// policy → camera / executor: [`crate::ActionChunkHeader`].
    Actions,
}

impl Stream {
    /// Every stream, in pipeline order.
    pub const ALL: [Stream; 5] = [
        Stream::Frames,
        Stream::S3df,
        Stream::R3df,
        Stream::Fused,
        Stream::Actions,
    ];

    /// The last segment of the service name.
    pub fn as_str(self) -> &'static str {
        match self {
            Stream::Frames => "frames",
            Stream::S3df => "s3df",
            Stream::R3df => "r3df",
            Stream::Fused => "fused",
            Stream::Actions => "actions",
        }
    }

    /// Subscribers the stream's service admits. Frames: the slow encoder, fast encoder, fuser, a
    /// recorder and one watcher (the camera node of an external source, or a probe); the others:
    /// their consumer, a recorder and two spare (probes, clients).
    pub fn max_subscribers(self) -> usize {
        match self {
            Stream::Frames => 5,
            _ => 4,
        }
    }

    /// Delivery in realtime mode. Frames are a queue (the fast encoder must see every frame, but the
    /// camera must never block on a slow consumer, so overflow is counted as drops); S3DF is latest
    /// value (only the newest key frame matters); actions are lossless.
    pub fn realtime_delivery(self) -> Delivery {
        match self {
            Stream::Frames | Stream::R3df | Stream::Fused => Delivery::Queue { depth: 4 },
            Stream::S3df => Delivery::Latest,
            Stream::Actions => Delivery::Lossless { depth: 4 },
        }
    }
}

/// Delivery of every stream in the deterministic modes (lockstep, naive): nothing is ever lost.
pub const DETERMINISTIC_DELIVERY: Delivery = Delivery::Lossless { depth: 4 };

/// How a stream treats a consumer that falls behind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Delivery {
    /// Keep only the newest sample; a late joiner gets it at once. The publisher never blocks.
    Latest,
    /// Keep the newest `depth` samples; older ones are overwritten and counted as drops by the
    /// receiver (sequence gaps). The publisher never blocks.
    Queue {
        /// Samples buffered per subscriber.
        depth: usize,
    },
    /// Never lose a sample: the publisher waits while a subscriber's `depth` buffer is full.
    Lossless {
        /// Samples buffered per subscriber.
        depth: usize,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn namespaces_are_validated() {
        assert!(Namespace::new("pipeline-1_a").is_ok());
        for bad in ["", "Upper", "-lead", "sl/ash", &"x".repeat(33)] {
            let e = Namespace::new(bad).unwrap_err().to_string();
            assert!(e.contains("invalid name"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn unique_namespaces_differ_and_are_valid() {
        let a = Namespace::unique("Transport Test");
        let b = Namespace::unique("Transport Test");
        assert_ne!(a, b);
        assert!(Namespace::new(a.as_str()).is_ok(), "{a}");
        let long = Namespace::unique("a-very-long-tag-indeed");
        assert!(long.as_str().len() <= MAX_NAMESPACE_LEN, "{long}");
    }

    #[test]
    fn service_names_are_namespaced() {
        let ns = Namespace::new("demo").unwrap();
        assert_eq!(ns.service_name(Stream::S3df), "r3dp/demo/s3df");
        let names: std::collections::HashSet<_> =
            Stream::ALL.iter().map(|s| ns.service_name(*s)).collect();
        assert_eq!(names.len(), Stream::ALL.len());
    }
}
