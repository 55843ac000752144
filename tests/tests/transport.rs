//! Transport integration tests: real processes, real iceoryx2 services, one namespace per test.

use iceoryx2::prelude::ZeroCopySend;
use r3dp_schemas::{
    Delivery, FrameHeader, MsgMeta, Namespace, SchemaError, Stream, TensorHeader, WireHeader,
};
use r3dp_tests::ChildGuard;
use r3dp_transport::{Error, PortOptions, ReadMode, Transport, WaitStrategy, pattern, wait_any};
use std::process::Command;
use std::time::{Duration, Instant};

const PEER: &str = env!("CARGO_BIN_EXE_r3dp-test-peer");

fn peer(ns: &Namespace, args: &[&str]) -> Command {
    let mut c = Command::new(PEER);
    c.arg("--ns").arg(ns.as_str()).args(args);
    c
}

fn frame_subscriber(
    tp: &Transport,
    delivery: Delivery,
    mode: ReadMode,
) -> r3dp_transport::Subscriber<FrameHeader> {
    tp.subscriber::<FrameHeader>(
        Stream::Frames,
        mode,
        PortOptions::default().delivery(delivery),
    )
    .expect("subscriber")
}

#[test]
fn thousand_two_view_frames_cross_processes_in_order_and_intact() {
    let ns = Namespace::unique("thousand");
    let tp = Transport::new(&ns, "receiver").unwrap();
    let mut sub = frame_subscriber(&tp, Delivery::Lossless { depth: 4 }, ReadMode::Queue);
    let mut publisher = ChildGuard::spawn(peer(&ns, &["publish-frames", "--count", "1000"]));

    let expected_bytes = 2 * 3 * 168 * 308;
    let mut reference = vec![0u8; expected_bytes];
    for want in 0..1000u64 {
        let s = sub
            .wait_next(Duration::from_secs(20))
            .unwrap()
            .unwrap_or_else(|| panic!("frame {want} did not arrive"));
        let h = *s.header();
        assert_eq!(h.frame_id, want, "out of order or lost");
        assert_eq!((h.num_views, h.height, h.width), (2, 168, 308));
        assert!(
            pattern::geometry_matches(&h),
            "K / T_cw corrupted in frame {want}"
        );
        assert_eq!(s.payload().len(), expected_bytes);
        pattern::fill(want, &mut reference);
        assert_eq!(
            pattern::checksum(s.payload()),
            pattern::checksum(&reference),
            "payload checksum of frame {want}"
        );
    }
    let st = sub.stats();
    assert_eq!((st.received, st.dropped, st.rejected), (1000, 0, 0));
    assert!(
        publisher
            .wait_for_line("sent 1000", Duration::from_secs(10))
            .contains("1000")
    );
    let status = publisher
        .wait_timeout(Duration::from_secs(5))
        .expect("publisher exits");
    assert!(status.success());
}

#[test]
fn fast_consumer_of_slow_producer_always_reads_the_newest_sample() {
    let ns = Namespace::unique("latest");
    let tp = Transport::new(&ns, "both").unwrap();
    let bytes = pattern::frame_header(0, 1, 4, 4, 0)
        .payload_bytes()
        .unwrap();
    let opts = PortOptions::new(bytes).delivery(Delivery::Latest);
    let mut publisher = tp.publisher::<FrameHeader>(Stream::Frames, opts).unwrap();
    let mut sub = tp
        .subscriber::<FrameHeader>(Stream::Frames, ReadMode::Latest, opts)
        .unwrap();
    let mut send = |id: u64| {
        let mut loan = publisher.loan(bytes).unwrap();
        *loan.header_mut() = pattern::frame_header(id, 1, 4, 4, 0);
        pattern::fill(id, loan.payload_mut());
        loan.send().unwrap();
    };
    let mut next_id = 0;
    for burst in [1u64, 5, 1, 3] {
        for _ in 0..burst {
            send(next_id);
            next_id += 1;
        }
        // The consumer polls many times per producer step: the first read is the newest, the rest empty.
        let got = sub.try_next().unwrap().expect("a sample");
        assert_eq!(got.header().frame_id, next_id - 1);
        drop(got);
        for _ in 0..10 {
            assert!(sub.try_next().unwrap().is_none(), "read a sample twice");
        }
    }
    let st = sub.stats();
    assert_eq!(st.received, 4);
    assert_eq!(st.superseded, (1 + 5 + 1 + 3) - 4);
    assert_eq!(st.dropped, 0);
}

#[test]
fn late_joining_subscriber_gets_the_latest_sample_without_waiting_for_the_next_send() {
    let ns = Namespace::unique("latejoin");
    let mut publisher = ChildGuard::spawn(peer(
        &ns,
        &[
            "publish-frames",
            "--count",
            "3",
            "--delivery",
            "latest",
            "--wait-subscribers",
            "0",
            "--views",
            "1",
            "--height",
            "8",
            "--width",
            "8",
            "--linger-ms",
            "20000",
        ],
    ));
    publisher.wait_for_line("sent 3", Duration::from_secs(20));
    // The publisher now sends nothing more; it only keeps its connections fresh.
    let tp = Transport::new(&ns, "late").unwrap();
    let mut sub = frame_subscriber(&tp, Delivery::Latest, ReadMode::Latest);
    let t0 = Instant::now();
    let s = sub
        .wait_next(Duration::from_secs(5))
        .unwrap()
        .expect("history sample");
    assert_eq!(s.header().frame_id, 2, "not the latest sample");
    assert!(
        t0.elapsed() < Duration::from_secs(2),
        "took {:?}",
        t0.elapsed()
    );
}

#[test]
fn sigkilled_publisher_is_replaced_and_the_subscriber_continues_without_manual_cleanup() {
    let ns = Namespace::unique("crash");
    let tp = Transport::new(&ns, "survivor").unwrap();
    let mut sub = frame_subscriber(&tp, Delivery::Queue { depth: 4 }, ReadMode::Queue);
    let args = |start: &'static str| {
        peer(
            &ns,
            &[
                "publish-frames",
                "--count",
                "0",
                "--start-id",
                start,
                "--delivery",
                "queue",
                "--period-us",
                "5000",
                "--views",
                "1",
                "--height",
                "16",
                "--width",
                "16",
            ],
        )
    };
    let mut first = ChildGuard::spawn(args("0"));
    for _ in 0..20 {
        let s = sub
            .wait_next(Duration::from_secs(20))
            .unwrap()
            .expect("frame from first publisher");
        assert!(s.header().frame_id < 1_000_000);
    }
    first.kill(); // SIGKILL: no chance to clean up its shared memory
    let mut second = ChildGuard::spawn(args("1000000"));
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut from_second = 0;
    while from_second < 20 {
        assert!(
            Instant::now() < deadline,
            "replacement publisher never reached the subscriber"
        );
        if let Some(s) = sub.wait_next(Duration::from_millis(200)).unwrap()
            && s.header().frame_id >= 1_000_000
        {
            assert!(pattern::geometry_matches(s.header()));
            from_second += 1;
        }
    }
    assert!(sub.stats().publisher_changes >= 1);
    second.signal(libc::SIGTERM);
    assert!(
        second
            .wait_timeout(Duration::from_secs(2))
            .expect("exits on SIGTERM")
            .success()
    );
}

#[test]
fn opening_a_stream_with_another_header_type_fails_naming_both() {
    let ns = Namespace::unique("mismatch");
    let tp = Transport::new(&ns, "owner").unwrap();
    let _publisher = tp
        .publisher::<FrameHeader>(Stream::Frames, PortOptions::new(64))
        .unwrap();
    let out = peer(&ns, &["open", "--header", "tensor"]).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "stderr: {stderr}");
    assert!(stderr.contains(FrameHeader::wire_type_name()), "{stderr}");
    assert!(stderr.contains(TensorHeader::wire_type_name()), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    // The right header opens fine.
    let ok = peer(&ns, &["open", "--header", "frame"]).output().unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
}

/// The frame header as a future schema version would name it: another version (and layout).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("r3dp.FrameHeader.v999")]
struct FrameHeaderV2 {
    meta: MsgMeta,
}

impl WireHeader for FrameHeaderV2 {
    const NAME: &'static str = "FrameHeaderV2";
    fn meta(&self) -> &MsgMeta {
        &self.meta
    }
    fn meta_mut(&mut self) -> &mut MsgMeta {
        &mut self.meta
    }
    fn payload_bytes(&self) -> Result<usize, SchemaError> {
        Ok(0)
    }
}

#[test]
fn opening_a_stream_of_another_schema_version_fails_naming_both() {
    let ns = Namespace::unique("version");
    let tp = Transport::new(&ns, "owner").unwrap();
    let _v1 = tp
        .publisher::<FrameHeader>(Stream::Frames, PortOptions::new(64))
        .unwrap();
    let err = match tp.subscriber::<FrameHeaderV2>(
        Stream::Frames,
        ReadMode::Queue,
        PortOptions::default(),
    ) {
        Err(e) => e,
        Ok(_) => panic!("a v999 subscriber opened the current version's stream"),
    };
    assert!(matches!(err, Error::HeaderMismatch { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(
        msg.contains(FrameHeader::wire_type_name()) && msg.contains("r3dp.FrameHeader.v999"),
        "{msg}"
    );
}

#[test]
fn payload_shorter_than_its_header_claims_is_rejected_and_the_stream_goes_on() {
    let ns = Namespace::unique("short");
    let tp = Transport::new(&ns, "both").unwrap();
    let good = pattern::frame_header(0, 2, 16, 16, 0);
    let bytes = good.payload_bytes().unwrap();
    let opts = PortOptions::new(bytes).delivery(Delivery::Queue { depth: 4 });
    let mut publisher = tp.publisher::<FrameHeader>(Stream::Frames, opts).unwrap();
    let mut sub = tp
        .subscriber::<FrameHeader>(Stream::Frames, ReadMode::Queue, opts)
        .unwrap();

    publisher.send_copy(good, &vec![1u8; bytes - 1]).unwrap(); // one byte short
    let good1 = pattern::frame_header(1, 2, 16, 16, 0);
    publisher.send_copy(good1, &vec![1u8; bytes]).unwrap();

    match sub.try_next() {
        Err(Error::BadSample {
            seq: 0,
            source: SchemaError::PayloadSize {
                expected, actual, ..
            },
            ..
        }) => {
            assert_eq!((expected, actual), (bytes, bytes - 1));
        }
        other => panic!(
            "expected a rejected sample, got {:?}",
            other.map(|o| o.map(|s| s.seq()))
        ),
    }
    let s = sub
        .try_next()
        .unwrap()
        .expect("the good sample after the bad one");
    assert_eq!(s.header().frame_id, 1);
    assert_eq!(sub.stats().rejected, 1);
}

#[test]
fn queue_reader_counts_overwritten_samples_as_drops() {
    let ns = Namespace::unique("drops");
    let tp = Transport::new(&ns, "both").unwrap();
    let bytes = pattern::frame_header(0, 1, 2, 2, 0)
        .payload_bytes()
        .unwrap();
    let opts = PortOptions::new(bytes).delivery(Delivery::Queue { depth: 4 });
    let mut publisher = tp.publisher::<FrameHeader>(Stream::Frames, opts).unwrap();
    let mut sub = tp
        .subscriber::<FrameHeader>(Stream::Frames, ReadMode::Queue, opts)
        .unwrap();
    let payload = vec![0u8; bytes];
    publisher
        .send_copy(pattern::frame_header(0, 1, 2, 2, 0), &payload)
        .unwrap();
    assert_eq!(sub.try_next().unwrap().unwrap().header().frame_id, 0);
    for id in 1..=10 {
        publisher
            .send_copy(pattern::frame_header(id, 1, 2, 2, 0), &payload)
            .unwrap();
    }
    let mut ids = vec![];
    while let Some(s) = sub.try_next().unwrap() {
        ids.push(s.header().frame_id);
    }
    assert_eq!(
        ids,
        vec![7, 8, 9, 10],
        "a queue keeps the newest `depth` samples in order"
    );
    let st = sub.stats();
    assert_eq!(st.dropped, 6);
    assert_eq!(st.received + st.dropped, 11, "sent = received + dropped");
}

#[test]
fn wait_any_wakes_on_whichever_subscriber_gets_a_sample() {
    let ns = Namespace::unique("waitany");
    let tp = Transport::new(&ns, "both").unwrap();
    let mut frames = tp
        .publisher::<FrameHeader>(Stream::Frames, PortOptions::new(64))
        .unwrap();
    let mut s3df_pub = tp
        .publisher::<TensorHeader>(Stream::S3df, PortOptions::new(64))
        .unwrap();
    let fsub = frame_subscriber(&tp, Stream::Frames.realtime_delivery(), ReadMode::Queue);
    let tsub = tp
        .subscriber::<TensorHeader>(Stream::S3df, ReadMode::Latest, PortOptions::default())
        .unwrap();
    let t0 = Instant::now();
    assert!(!wait_any(&[&fsub, &tsub], Duration::from_millis(100)).unwrap());
    assert!(t0.elapsed() >= Duration::from_millis(100));

    let mut h = TensorHeader {
        kind: 1,
        dtype: 1,
        ..Default::default()
    };
    h.set_shape(&[16]);
    s3df_pub.send_copy(h, &[0u8; 64]).unwrap();
    assert!(wait_any(&[&fsub, &tsub], Duration::from_secs(5)).unwrap());
    assert!(tsub.has_pending() && !fsub.has_pending());
    let _ = &mut frames;
}

/// Each wait strategy says where it caught its samples — after sleeping on the event, while
/// busy-polling, or in predict's spin window once two samples have given it the period. Samples
/// come every 40 ms from a publisher on another thread; predict's ± 8 ms window is wide enough
/// that timer jitter leaves most of them inside it (the first two never come in it: until two
/// samples have given the period, predict waits on the event).
#[test]
fn each_wait_strategy_counts_where_it_caught_its_samples() {
    const N: u64 = 12;
    let delivery = Delivery::Lossless { depth: 4 };
    for strategy in [
        WaitStrategy::Event,
        WaitStrategy::BusyPoll,
        WaitStrategy::Predict {
            margin: Duration::from_millis(8),
        },
    ] {
        let ns = Namespace::unique("wait");
        let tp = Transport::new(&ns, "rx").unwrap();
        let mut sub = tp
            .subscriber::<TensorHeader>(
                Stream::Fused,
                ReadMode::Queue,
                PortOptions::default().delivery(delivery),
            )
            .unwrap();
        sub.set_wait_strategy(strategy);
        let tx_ns = ns.clone();
        let tx = std::thread::spawn(move || {
            let tp = Transport::new(&tx_ns, "tx").unwrap();
            let mut p = tp
                .publisher::<TensorHeader>(Stream::Fused, PortOptions::new(64).delivery(delivery))
                .unwrap();
            assert!(p.wait_for_subscribers(1, Duration::from_secs(10)).unwrap());
            let mut h = TensorHeader {
                kind: 1,
                dtype: 1,
                ..Default::default()
            };
            h.set_shape(&[16]); // 16 f32
            for _ in 0..N {
                std::thread::sleep(Duration::from_millis(40));
                p.send_copy(h, &[0u8; 64]).unwrap();
            }
        });
        for i in 0..N {
            assert!(
                sub.wait_next(Duration::from_secs(10)).unwrap().is_some(),
                "{strategy:?}: sample {i} did not come"
            );
        }
        tx.join().unwrap();
        let s = sub.stats();
        assert_eq!(s.received, N, "{strategy:?}");
        // A sample already there when `wait_next` was called counts as neither.
        assert!(
            s.caught_spinning + s.caught_sleeping <= N,
            "{strategy:?}: {s:?}"
        );
        match strategy {
            WaitStrategy::Event => {
                assert_eq!(s.caught_spinning, 0, "{s:?}");
                assert!(s.caught_sleeping >= N / 2, "{s:?}");
            }
            WaitStrategy::BusyPoll => {
                assert_eq!(s.caught_sleeping, 0, "{s:?}");
                assert!(s.caught_spinning >= N / 2, "{s:?}");
            }
            WaitStrategy::Predict { .. } => {
                assert!(
                    s.caught_spinning <= N - 2,
                    "{s:?}: the first two come by the event"
                );
                assert!(
                    s.caught_spinning >= N / 2,
                    "{s:?}: predict never reached its window"
                );
            }
        }
    }
}

#[test]
fn sigterm_stops_a_blocked_subscriber_within_one_second() {
    let ns = Namespace::unique("sigterm");
    let mut child = ChildGuard::spawn(peer(&ns, &["subscribe-forever"]));
    child.wait_for_line("ready", Duration::from_secs(20));
    std::thread::sleep(Duration::from_millis(200)); // let it block in its wait
    let t0 = Instant::now();
    child.signal(libc::SIGTERM);
    let status = child
        .wait_timeout(Duration::from_secs(1))
        .expect("still running 1 s after SIGTERM");
    assert!(t0.elapsed() < Duration::from_secs(1));
    assert!(status.success(), "{status:?}");
    assert!(child.rest_of_stdout().contains("clean exit"));
}

#[test]
fn a_publishers_data_segment_reserves_its_worst_case_chunks_and_no_more() {
    let ns = Namespace::unique("segment");
    let tp = Transport::new(&ns, "owner").unwrap();
    let bytes = 1usize << 20;
    let _publisher = tp
        .publisher::<TensorHeader>(Stream::R3df, PortOptions::new(bytes))
        .unwrap();
    let reserved: u64 = Transport::leftovers(&ns)
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "data"))
        .map(|p| std::fs::metadata(p).unwrap().len())
        .sum();
    // 4 subscribers × (queue 4 + 2 borrowed) + history 1 + 2 loans = 27 chunks of 1 MiB plus headers.
    // (A 64-byte-aligned `[u8]` payload used to reserve 64 bytes per byte: 1.7 GiB here.)
    let chunk = bytes as u64;
    assert!(
        (27 * chunk..=30 * chunk).contains(&reserved),
        "data segment of {reserved} bytes for 1 MiB chunks"
    );
}

/// Everything a pipeline leaves on disk and in `/dev/shm` belongs to its user alone (#19): shared
/// memory (frames, features, chunks and their management), event sockets and files `0600` or
/// `0400`, the node counter made `0600`, folders writable by no one else.
#[test]
fn a_pipelines_shared_memory_sockets_and_files_are_owner_only() {
    use std::os::unix::fs::{FileTypeExt, MetadataExt};
    if r3dp_transport::access::SHARED_ACCESS {
        eprintln!("the shared-access build opens everything to every user: nothing to check");
        return;
    }
    let ns = Namespace::unique("access");
    let tp = Transport::new(&ns, "owner").unwrap();
    let mut publisher = tp
        .publisher::<FrameHeader>(Stream::Frames, PortOptions::new(4096))
        .unwrap();
    let _sub = frame_subscriber(&tp, Stream::Frames.realtime_delivery(), ReadMode::Latest);
    let mut loan = publisher.loan(16).unwrap();
    *loan.header_mut() = pattern::frame_header(0, 1, 2, 2, 0);
    loan.send().unwrap();
    let prefix = Transport::shm_prefix(&ns);
    let mut files: Vec<std::path::PathBuf> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .map(|e| e.path())
        .collect();
    let mut dirs = vec![Transport::runtime_dir(&ns)];
    while let Some(d) = dirs.pop() {
        let m = std::fs::symlink_metadata(&d).unwrap();
        assert_eq!(m.mode() & 0o022, 0, "{} mode {:o}", d.display(), m.mode());
        for e in std::fs::read_dir(&d).unwrap().flatten() {
            if e.file_type().unwrap().is_dir() {
                dirs.push(e.path());
            } else {
                files.push(e.path());
            }
        }
    }
    let kinds = |f: &std::path::Path| std::fs::symlink_metadata(f).unwrap().file_type();
    assert!(
        files.iter().any(|f| f.to_string_lossy().ends_with(".data")),
        "no shared-memory data segment among {files:?}"
    );
    assert!(
        files.iter().any(|f| kinds(f).is_socket()),
        "no event socket among {files:?}"
    );
    assert!(
        files
            .iter()
            .any(|f| f.to_string_lossy().ends_with(".global_mgmt")),
        "no node counter among {files:?}"
    );
    for f in &files {
        let m = std::fs::symlink_metadata(f).unwrap();
        assert_eq!(
            m.mode() & 0o077,
            0,
            "{} is mode {:o}: group or others can reach it",
            f.display(),
            m.mode() & 0o777
        );
    }
    // The runtime folder above the namespace's is private too (unless it is a sticky shared one
    // such as R3DP_RUNTIME_DIR=/tmp, where only the namespace's own folder must be).
    let base = Transport::runtime_dir(&ns).parent().unwrap().to_owned();
    let m = std::fs::metadata(&base).unwrap();
    assert!(
        m.mode() & 0o1000 != 0 || m.mode() & 0o022 == 0,
        "{} mode {:o}",
        base.display(),
        m.mode()
    );
}
