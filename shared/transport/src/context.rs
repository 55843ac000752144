//! The per-process transport: namespace → iceoryx2 config → node → typed ports.

use crate::block::Block;
use crate::{Delivery, Error, Namespace, Publisher, ReadMode, Result, Stream, Subscriber};
use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use r3dp_schemas::WireHeader;
use std::mem::ManuallyDrop;
use std::path::PathBuf;

/// Longest `root path + prefix` iceoryx2 can live with: it names event sockets
/// `<root><prefix><u128 listener id>.event`, and a Unix socket path holds at most 107 bytes.
pub(crate) const MAX_ROOT_AND_PREFIX: usize = 107 - 39 - ".event".len();
/// Event id a new notifier (publisher) emits; samples use the default id 0.
pub(crate) const NOTIFIER_CREATED_EVENT: usize = 1;
/// Notifiers of a stream's event service: its publisher, and a restarted one whose predecessor's
/// node is not cleaned yet.
pub(crate) const MAX_NOTIFIERS: usize = 2;
/// Samples a subscriber may hold at once (the one being processed plus one just received).
pub(crate) const MAX_BORROWED: usize = 2;
/// Publishers per stream: one producer each.
pub(crate) const MAX_PUBLISHERS: usize = 1;

/// The iceoryx2 QoS of a delivery: (subscriber buffer, history, safe overflow).
pub(crate) fn qos(delivery: Delivery) -> (usize, usize, bool) {
    match delivery {
        Delivery::Latest => (1, 1, true),
        Delivery::Queue { depth } => (depth.max(1), 1, true),
        Delivery::Lossless { depth } => (depth.max(1), 0, false),
    }
}

/// Options of one port. The service is created by whichever side comes first, with these QoS; the other
/// side must ask for the same [`Delivery`].
#[derive(Debug, Clone, Copy)]
pub struct PortOptions {
    /// Largest payload a publisher will loan, bytes. Shared memory for the worst case is reserved up
    /// front from this (see the iceoryx2 notes on sizing). Ignored by subscribers.
    pub max_payload_bytes: usize,
    /// Delivery semantics; `None` means [`Stream::realtime_delivery`].
    pub delivery: Option<Delivery>,
    /// Subscribers the service admits; `None` means [`Stream::max_subscribers`]. Every port of a
    /// stream must ask for the same number (the creator's is the service's).
    pub max_subscribers: Option<usize>,
}

impl PortOptions {
    /// Options for a publisher of payloads up to `max_payload_bytes`.
    pub fn new(max_payload_bytes: usize) -> Self {
        Self {
            max_payload_bytes,
            delivery: None,
            max_subscribers: None,
        }
    }

    /// Overrides the stream's default delivery.
    pub fn delivery(mut self, delivery: Delivery) -> Self {
        self.delivery = Some(delivery);
        self
    }

    /// Sets how many subscribers the service admits.
    pub fn max_subscribers(mut self, n: usize) -> Self {
        self.max_subscribers = Some(n.max(1));
        self
    }
}

impl Default for PortOptions {
    fn default() -> Self {
        Self::new(0)
    }
}

/// The pub/sub service of a stream and its twin event service (same name).
type Services<H> = (
    publish_subscribe::PortFactory<ipc::Service, [Block], H>,
    event::PortFactory<ipc::Service>,
);

/// 32-bit FNV-1a: a stable, dependency-free hash for the shared-memory prefix.
fn fnv1a32(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0x811c_9dc5, |h, &b| {
        (h ^ u32::from(b)).wrapping_mul(0x0100_0193)
    })
}

/// One process's view of a pipeline namespace: its iceoryx2 node and configuration.
///
/// Ports are `!Send` (iceoryx2's `ipc::Service`), so a `Transport` and its ports stay on one thread.
pub struct Transport {
    namespace: Namespace,
    config: Config,
    // Dropped by hand in `Drop`, before the empty runtime directories are removed.
    node: ManuallyDrop<Node<ipc::Service>>,
    root: PathBuf,
}

impl Drop for Transport {
    fn drop(&mut self) {
        // SAFETY: `node` is not used after this; `drop` runs once.
        unsafe { ManuallyDrop::drop(&mut self.node) };
        // Leave no empty per-namespace directories behind; `remove_dir` refuses non-empty ones, so
        // another live process in the namespace keeps its files.
        for sub in ["nodes", "services", ""] {
            let _ = std::fs::remove_dir(self.root.join(sub));
        }
    }
}

impl Transport {
    /// Creates the node `node_name` in `namespace`, removes what dead processes left behind in it, and
    /// installs the SIGINT/SIGTERM handler of [`crate::shutdown`].
    pub fn new(namespace: &Namespace, node_name: &str) -> Result<Self> {
        crate::shutdown::install()?;
        let config = Self::config_for(namespace)?;
        let setup =
            |what: String, source: Option<Box<dyn std::error::Error + Send + Sync>>| Error::Setup {
                namespace: namespace.to_string(),
                what,
                source,
            };
        let name = NodeName::new(node_name).map_err(|e| {
            setup(
                format!("invalid node name {node_name:?}"),
                Some(Box::new(e)),
            )
        })?;
        // The runtime folder holds the event sockets: it must be ours alone (`access`).
        let base = Self::runtime_root();
        let root = base.join(namespace.as_str());
        crate::access::create_private_dir(&base, &root).map_err(|w| setup(w, None))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| setup("cannot create iceoryx2 node".into(), Some(Box::new(e))))?;
        for f in crate::access::restrict_node_counter(&Self::shm_prefix(namespace)) {
            tracing::warn!(
                file = %f,
                "another user owns this namespace's iceoryx2 node counter: it can disturb node ids \
                 (no frames or features are readable through it)"
            );
        }
        let tp = Self {
            namespace: namespace.clone(),
            config,
            node: ManuallyDrop::new(node),
            root,
        };
        let cleaned = tp.cleanup_dead_nodes();
        if cleaned > 0 {
            tracing::info!(namespace = %namespace, cleaned, "removed resources of dead processes");
        }
        Ok(tp)
    }

    /// The iceoryx2 configuration of a namespace: root `$R3DP_RUNTIME_DIR/<ns>/` (default
    /// `<tmp>/r3dp-<uid>/<ns>/`, one folder per user) and shared-memory prefix `r3dp<hash of ns>_`, dead-node cleanup on.
    ///
    /// The prefix is a hash rather than the name because iceoryx2 names its event sockets
    /// `<root><prefix><id>.event` and Unix socket paths are short (107 bytes).
    pub fn config_for(namespace: &Namespace) -> Result<Config> {
        let bad = |what: String| Error::Setup {
            namespace: namespace.to_string(),
            what,
            source: None,
        };
        let mut config = Config::default();
        let prefix = Self::shm_prefix(namespace);
        config.global.prefix = FileName::new(prefix.as_bytes())
            .map_err(|e| bad(format!("prefix {prefix:?} is not a valid file name: {e:?}")))?;
        let root = Self::runtime_root().join(namespace.as_str());
        let root = format!("{}/", root.display());
        if root.len() + prefix.len() > MAX_ROOT_AND_PREFIX {
            return Err(bad(format!(
                "runtime directory {root:?} is too long: iceoryx2's socket paths allow at most {} \
                 bytes of directory (set R3DP_RUNTIME_DIR to a shorter path)",
                MAX_ROOT_AND_PREFIX - prefix.len()
            )));
        }
        config.global.set_root_path(
            &Path::new(root.as_bytes())
                .map_err(|e| bad(format!("root path {root:?} is not valid: {e:?}")))?,
        );
        config.global.node.cleanup_dead_nodes_on_creation = true;
        config.global.node.cleanup_dead_nodes_on_destruction = true;
        config.global.service.cleanup_dead_nodes_on_open = true;
        Ok(config)
    }

    /// Files iceoryx2 holds for `namespace` right now: everything under its root folder and its
    /// shared-memory segments in `/dev/shm`. Empty once every process of the namespace is gone and
    /// cleaned up (the supervisor's and the tests' check for leftovers). Not counted: the 16-byte
    /// `*.global_mgmt` node counter, which iceoryx2 0.10 keeps per domain by design (persistent,
    /// without owner; removing it is only safe when no process could still join the domain).
    pub fn leftovers(namespace: &Namespace) -> Vec<PathBuf> {
        fn walk(dir: &std::path::Path, out: &mut Vec<PathBuf>) {
            let Ok(entries) = std::fs::read_dir(dir) else {
                return;
            };
            for e in entries.flatten() {
                let p = e.path();
                if p.is_dir() {
                    walk(&p, out);
                } else {
                    out.push(p);
                }
            }
        }
        let mut out = Vec::new();
        walk(&Self::runtime_root().join(namespace.as_str()), &mut out);
        let prefix = Self::shm_prefix(namespace);
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            out.extend(
                entries
                    .flatten()
                    .filter(|e| {
                        let name = e.file_name().to_string_lossy().into_owned();
                        name.starts_with(&prefix) && !name.ends_with(".global_mgmt")
                    })
                    .map(|e| e.path()),
            );
        }
        out
    }

    /// Name prefix of `namespace`'s shared-memory segments in `/dev/shm`: a hash of this user's id
    /// and the namespace, so two users' pipelines of the same name never meet in `/dev/shm`
    /// (`/dev/shm` is one folder for everyone).
    pub fn shm_prefix(namespace: &Namespace) -> String {
        // SAFETY: geteuid has no preconditions and cannot fail.
        let uid = unsafe { libc::geteuid() };
        let key = format!("{uid}/{}", namespace.as_str());
        format!("r3dp{:08x}_", fnv1a32(key.as_bytes()))
    }

    /// The folder of `namespace`'s iceoryx2 node and service files and event sockets.
    pub fn runtime_dir(namespace: &Namespace) -> PathBuf {
        Self::runtime_root().join(namespace.as_str())
    }

    fn runtime_root() -> PathBuf {
        std::env::var_os("R3DP_RUNTIME_DIR")
            .map(PathBuf::from)
            .unwrap_or_else(|| {
                // SAFETY: geteuid has no preconditions and cannot fail.
                let uid = unsafe { libc::geteuid() };
                std::env::temp_dir().join(format!("r3dp-{uid}"))
            })
    }

    /// The namespace.
    pub fn namespace(&self) -> &Namespace {
        &self.namespace
    }

    /// Removes the resources of every dead node in this namespace; returns how many were cleaned.
    pub fn cleanup_dead_nodes(&self) -> usize {
        let mut cleaned = 0;
        let _ = Node::<ipc::Service>::list(&self.config, |state| {
            if let NodeState::Dead(view) = state
                && view.try_remove_stale_resources().is_ok()
            {
                cleaned += 1;
            }
            CallbackProgression::Continue
        });
        cleaned
    }

    /// A publisher on `stream`. Its shared-memory segment is reserved in full here: where `/dev/shm`
    /// is too small, this fails with [`Error::ShmTooSmall`] instead of a SIGBUS later.
    pub fn publisher<H: WireHeader>(
        &self,
        stream: Stream,
        opts: PortOptions,
    ) -> Result<Publisher<H>> {
        let name = self.namespace.service_name(stream);
        let delivery = opts.delivery.unwrap_or(stream.realtime_delivery());
        let subscribers = opts.max_subscribers.unwrap_or(stream.max_subscribers());
        let (pubsub, event) = self.open_services::<H>(&name, delivery, subscribers)?;
        let prefix = Self::shm_prefix(&self.namespace);
        let before = crate::shm::data_segments(&prefix);
        let publisher = Publisher::create(
            name.clone(),
            pubsub,
            event,
            delivery,
            opts.max_payload_bytes,
            || {
                self.node
                    .blocking_cleanup_dead_nodes(std::time::Duration::from_millis(500));
            },
        )?;
        // Now, not at the first chunk written past the room (a SIGBUS): see `shm`.
        crate::shm::reserve_new(&name, &prefix, &before)?;
        Ok(publisher)
    }

    /// A subscriber on `stream`, reading every sample in order or only the newest.
    pub fn subscriber<H: WireHeader>(
        &self,
        stream: Stream,
        mode: ReadMode,
        opts: PortOptions,
    ) -> Result<Subscriber<H>> {
        let name = self.namespace.service_name(stream);
        let delivery = opts.delivery.unwrap_or(stream.realtime_delivery());
        let subscribers = opts.max_subscribers.unwrap_or(stream.max_subscribers());
        let (pubsub, event) = self.open_services::<H>(&name, delivery, subscribers)?;
        Subscriber::create(name, pubsub, event, delivery, mode)
    }

    fn open_services<H: WireHeader>(
        &self,
        name: &str,
        delivery: Delivery,
        max_subscribers: usize,
    ) -> Result<Services<H>> {
        let open_err = |what, e: Box<dyn std::error::Error + Send + Sync>| Error::Open {
            service: name.to_owned(),
            what,
            source: e,
        };
        let service_name =
            ServiceName::new(name).map_err(|e| open_err("parse the service name", Box::new(e)))?;
        let (buffer, history, safe_overflow) = qos(delivery);
        let pubsub = self
            .node
            .service_builder(&service_name)
            .publish_subscribe::<[Block]>()
            .user_header::<H>()
            .enable_safe_overflow(safe_overflow)
            .subscriber_max_buffer_size(buffer)
            .history_size(history)
            .subscriber_max_borrowed_samples(MAX_BORROWED)
            .max_subscribers(max_subscribers)
            .max_publishers(MAX_PUBLISHERS)
            .open_or_create();
        let pubsub = match pubsub {
            Ok(p) => p,
            Err(PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                PublishSubscribeOpenError::IncompatibleTypes,
            )) => return Err(self.header_mismatch::<H>(name, &service_name)),
            Err(e) => {
                return Err(open_err(
                    "open or create the publish-subscribe service",
                    Box::new(e),
                ));
            }
        };
        let event = self
            .node
            .service_builder(&service_name)
            .event()
            // A new publisher's notifier wakes waiting subscribers, which then connect to it at once
            // (iceoryx2 connects a subscriber to a publisher inside its next `receive`).
            .notifier_created_event(EventId::new(NOTIFIER_CREATED_EVENT))
            .max_notifiers(MAX_NOTIFIERS)
            .max_listeners(max_subscribers + 1)
            .open_or_create()
            .map_err(|e| open_err("open or create the event service", Box::new(e)))?;
        Ok((pubsub, event))
    }

    /// Builds the error for an existing service with another header, naming both types.
    fn header_mismatch<H: WireHeader>(&self, name: &str, service_name: &ServiceName) -> Error {
        let (found, found_size) = match ipc::Service::details(
            service_name,
            &self.config,
            MessagingPattern::PublishSubscribe,
        ) {
            Ok(Some(details)) => {
                let t = details
                    .static_details
                    .publish_subscribe()
                    .message_type_details()
                    .user_header;
                (t.type_name().to_string(), t.size())
            }
            _ => ("<unknown: service details unreadable>".to_owned(), 0),
        };
        Error::HeaderMismatch {
            service: name.to_owned(),
            expected: H::wire_type_name().to_owned(),
            expected_size: size_of::<H>(),
            found,
            found_size,
        }
    }
}
