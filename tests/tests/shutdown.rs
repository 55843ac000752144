//! Shutdown while a lossless send waits on a full subscriber. Its own test binary: the shutdown flag
//! is process-wide, and setting it would stop every other test's waits.

use r3dp_schemas::{Delivery, FrameHeader, Namespace, Stream, WireHeader};
use r3dp_transport::{Error, PortOptions, ReadMode, Transport, pattern, shutdown};
use std::time::{Duration, Instant};

#[test]
fn a_lossless_send_blocked_on_a_full_subscriber_ends_as_interrupted_at_shutdown() {
    let ns = Namespace::unique("interrupt");
    let tp = Transport::new(&ns, "both").unwrap();
    let h = pattern::frame_header(0, 1, 4, 4, 0);
    let bytes = h.payload_bytes().unwrap();
    let opts = PortOptions::new(bytes).delivery(Delivery::Lossless { depth: 1 });
    let mut publisher = tp.publisher::<FrameHeader>(Stream::Frames, opts).unwrap();
    let _never_reads = tp
        .subscriber::<FrameHeader>(Stream::Frames, ReadMode::Queue, opts)
        .unwrap();
    assert!(
        publisher
            .wait_for_subscribers(1, Duration::from_secs(5))
            .unwrap()
    );
    let first = publisher.send_copy(h, &vec![0u8; bytes]).unwrap();
    assert_eq!(
        first.subscribers, 1,
        "the first sample fills the subscriber"
    );

    let t0 = Instant::now();
    let stopper = std::thread::spawn(|| {
        std::thread::sleep(Duration::from_millis(300));
        shutdown::request();
    });
    let second = publisher.send_copy(h, &vec![0u8; bytes]);
    stopper.join().unwrap();
    let waited = t0.elapsed();
    assert!(
        waited >= Duration::from_millis(250),
        "the send must wait for the full subscriber, returned after {waited:?}: {second:?}"
    );
    match second {
        Err(Error::Interrupted { service }) => assert!(service.ends_with("frames"), "{service}"),
        other => panic!("expected Error::Interrupted, got {other:?}"),
    }
}
