//! The five service processes on synthetic frames with the CPU presets (random weights), each test in
//! its own iceoryx2 namespace.

use r3dp_schemas::{ActionChunkHeader, Delivery, Namespace, Stream, TensorHeader};
use r3dp_tests::{ChildGuard, one_pipeline};
use r3dp_transport::{PortOptions, ReadMode, Subscriber, Transport};
use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

const CAMERA: &str = env!("CARGO_BIN_EXE_camera");

const SLOW: &str = env!("CARGO_BIN_EXE_slow-encoder");
const FAST: &str = env!("CARGO_BIN_EXE_fast-encoder");
const FUSER: &str = env!("CARGO_BIN_EXE_fuser");
const POLICY: &str = env!("CARGO_BIN_EXE_policy");

struct Pipeline {
    services: Vec<(&'static str, ChildGuard)>,
    camera: Option<ChildGuard>,
}

fn command(
    bin: &str,
    ns: &Namespace,
    mode: &str,
    tau: u64,
    out: &std::path::Path,
    extra: &[&str],
) -> Command {
    let mut c = Command::new(bin);
    c.args([
        "--namespace",
        ns.as_str(),
        "--mode",
        mode,
        "--tau",
        &tau.to_string(),
        "--rate-hz",
        "20",
    ])
    .arg("--out")
    .arg(out)
    .args(extra)
    // Five processes share two cores: one thread each.
    .env("RAYON_NUM_THREADS", "1")
    .env("CANDLE_NUM_THREADS", "1");
    c
}

impl Pipeline {
    /// Starts slow-encoder, fast-encoder, fuser and policy and waits until each is ready.
    fn start(ns: &Namespace, mode: &str, tau: u64, out: &std::path::Path) -> Self {
        Self::start_with(ns, mode, tau, out, &[])
    }

    /// As `start`, with extra arguments for the slow encoder.
    fn start_with(
        ns: &Namespace,
        mode: &str,
        tau: u64,
        out: &std::path::Path,
        slow_extra: &[&str],
    ) -> Self {
        let mut services = Vec::new();
        for (name, bin) in [
            ("slow-encoder", SLOW),
            ("fast-encoder", FAST),
            ("fuser", FUSER),
            ("policy", POLICY),
        ] {
            let extra = if name == "slow-encoder" {
                slow_extra
            } else {
                &[]
            };
            services.push((
                name,
                ChildGuard::spawn(command(bin, ns, mode, tau, out, extra)),
            ));
        }
        for (_, s) in &mut services {
            s.wait_for_line("ready", Duration::from_secs(120));
        }
        Self {
            services,
            camera: None,
        }
    }

    fn start_camera(
        &mut self,
        ns: &Namespace,
        mode: &str,
        tau: u64,
        out: &std::path::Path,
        frames: u64,
    ) {
        self.start_camera_with(ns, mode, tau, out, &["--frames", &frames.to_string()]);
    }

    fn start_camera_with(
        &mut self,
        ns: &Namespace,
        mode: &str,
        tau: u64,
        out: &std::path::Path,
        args: &[&str],
    ) {
        let mut cam = ChildGuard::spawn(command(CAMERA, ns, mode, tau, out, args));
        cam.wait_for_line("ready", Duration::from_secs(120));
        self.camera = Some(cam);
    }

    /// SIGTERM to every process; each must exit cleanly within 2 s.
    fn stop(mut self) -> BTreeMap<&'static str, String> {
        let mut all: Vec<(&'static str, ChildGuard)> = self.services.drain(..).collect();
        if let Some(c) = self.camera.take() {
            all.push(("camera", c));
        }
        for (_, c) in &all {
            c.signal(libc::SIGTERM);
        }
        let mut stdout = BTreeMap::new();
        for (name, c) in &mut all {
            let status = c
                .wait_timeout(Duration::from_secs(2))
                .unwrap_or_else(|| panic!("{name} still running 2 s after SIGTERM"));
            assert!(status.success(), "{name} exited with {status:?}");
            stdout.insert(*name, c.rest_of_stdout());
        }
        stdout
    }
}

/// What the test process sees on the output streams, by frame id.
#[derive(Default)]
struct Seen {
    r3df_key: BTreeMap<u64, Vec<u64>>,
    /// Arrival time of each R3DF, in order.
    r3df_at: Vec<Instant>,
    fused: BTreeMap<u64, usize>,
    actions: BTreeMap<u64, Vec<Vec<u8>>>,
}

struct Taps {
    r3df: Subscriber<TensorHeader>,
    fused: Subscriber<TensorHeader>,
    actions: Subscriber<ActionChunkHeader>,
}

impl Taps {
    fn open(tp: &Transport) -> Self {
        Self::open_with(tp, Some(Delivery::Lossless { depth: 4 }))
    }

    /// `delivery: None` means each stream's realtime delivery.
    fn open_with(tp: &Transport, delivery: Option<Delivery>) -> Self {
        let o =
            |s: Stream| PortOptions::default().delivery(delivery.unwrap_or(s.realtime_delivery()));
        let mut t = Self {
            r3df: tp
                .subscriber(Stream::R3df, ReadMode::Queue, o(Stream::R3df))
                .unwrap(),
            fused: tp
                .subscriber(Stream::Fused, ReadMode::Queue, o(Stream::Fused))
                .unwrap(),
            actions: tp
                .subscriber(Stream::Actions, ReadMode::Queue, o(Stream::Actions))
                .unwrap(),
        };
        // Connect to the (existing) publishers now, before the first frame flows.
        for _ in 0..3 {
            t.drain(&mut Seen::default());
            std::thread::sleep(Duration::from_millis(100));
        }
        t
    }

    fn drain(&mut self, seen: &mut Seen) {
        while let Some(s) = self.r3df.try_next().unwrap() {
            seen.r3df_key
                .entry(s.header().source_frame_id)
                .or_default()
                .push(s.header().keyframe_id);
            seen.r3df_at.push(Instant::now());
        }
        while let Some(s) = self.fused.try_next().unwrap() {
            *seen.fused.entry(s.header().source_frame_id).or_default() += 1;
        }
        while let Some(s) = self.actions.try_next().unwrap() {
            seen.actions
                .entry(s.header().obs_frame_id)
                .or_default()
                .push(s.payload().to_vec());
        }
    }

    /// Reads until every frame id below `n` has an action chunk, or `timeout`.
    fn collect(&mut self, n: u64, timeout: Duration) -> Seen {
        self.collect_until(timeout, |s| s.actions.len() as u64 >= n)
    }

    /// Reads until `done(seen)` or `timeout`.
    fn collect_until(&mut self, timeout: Duration, mut done: impl FnMut(&Seen) -> bool) -> Seen {
        let mut seen = Seen::default();
        let deadline = Instant::now() + timeout;
        while !done(&seen) && Instant::now() < deadline {
            self.drain(&mut seen);
            std::thread::sleep(Duration::from_millis(5));
        }
        // A moment longer, to catch duplicates.
        std::thread::sleep(Duration::from_millis(300));
        self.drain(&mut seen);
        seen
    }
}

fn run_lockstep(tag: &str, frames: u64, tau: u64) -> Seen {
    let ns = Namespace::unique(tag);
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut p = Pipeline::start(&ns, "lockstep", tau, &out);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open(&tp);
    p.start_camera(&ns, "lockstep", tau, &out, frames);
    let seen = taps.collect(frames, Duration::from_secs(240));
    p.stop();
    for stage in ["camera", "slow_encoder", "fast_encoder", "fuser", "policy"] {
        assert!(
            out.join(format!("{stage}.json")).exists(),
            "{stage} wrote no latency histograms"
        );
    }
    let _ = std::fs::remove_dir_all(out);
    seen
}

#[test]
fn five_processes_yield_exactly_one_r3df_embedding_and_chunk_per_frame_with_lockstep_key_frames() {
    let _one = one_pipeline();
    let (frames, tau) = (100, 8);
    let seen = run_lockstep("lockstep", frames, tau);
    let ids: Vec<u64> = (0..frames).collect();
    assert_eq!(
        seen.r3df_key.keys().copied().collect::<Vec<_>>(),
        ids,
        "R3DF frame ids"
    );
    assert_eq!(
        seen.fused.keys().copied().collect::<Vec<_>>(),
        ids,
        "fused frame ids"
    );
    assert_eq!(
        seen.actions.keys().copied().collect::<Vec<_>>(),
        ids,
        "action chunk frame ids"
    );
    for id in 0..frames {
        assert_eq!(seen.r3df_key[&id].len(), 1, "frame {id}: R3DF count");
        assert_eq!(seen.fused[&id], 1, "frame {id}: embedding count");
        assert_eq!(seen.actions[&id].len(), 1, "frame {id}: chunk count");
        // Key frames are exactly the ids ≡ 0 (mod τ): every R3DF derives from the last of them.
        assert_eq!(
            seen.r3df_key[&id][0],
            id - id % tau,
            "frame {id}: key frame"
        );
        assert_eq!(seen.actions[&id][0].len(), 8 * 10 * 4);
    }
}

#[test]
fn two_lockstep_runs_give_bit_identical_action_chunks() {
    let _one = one_pipeline();
    let a = run_lockstep("determ-a", 24, 4);
    let b = run_lockstep("determ-b", 24, 4);
    assert_eq!(a.actions.len(), 24);
    assert_eq!(a.actions, b.actions);
}

/// The simulator camera closes the loop: it executes the policy's chunks (random weights, so the arms
/// wander) and every frame still yields one chunk.
#[test]
fn the_simulator_camera_closes_the_loop_through_the_pipeline() {
    let _one = one_pipeline();
    let ns = Namespace::unique("simloop");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let (frames, tau) = (40, 4);
    let mut p = Pipeline::start(&ns, "lockstep", tau, &out);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open(&tp);
    p.start_camera_with(
        &ns,
        "lockstep",
        tau,
        &out,
        &[
            "--frames",
            &frames.to_string(),
            "--source",
            "sim",
            "--task",
            "stack-blocks",
        ],
    );
    let seen = taps.collect(frames, Duration::from_secs(240));
    let stdout = p.stop();
    assert_eq!(seen.actions.len() as u64, frames, "one chunk per frame");
    let cam = &stdout["camera"];
    let held: u64 = cam
        .split("episodes ended")
        .nth(1)
        .and_then(|r| r.split(", ").nth(1))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no simulator report in: {cam}"));
    assert!(cam.contains("simulator stack-blocks"), "{cam}");
    assert!(
        held < frames - 1,
        "the simulator executed policy steps: {cam}"
    );
    let _ = std::fs::remove_dir_all(out);
}

/// Replay publishes the recorded frames bit for bit (pixels, K, T_cw, proprio), ids consecutive.
#[test]
fn replaying_a_recording_publishes_its_frames_bit_exact() {
    let _one = one_pipeline();
    let dir = std::env::temp_dir().join(format!("r3dp-replay-{}", std::process::id()));
    let file = dir.join("ep.mcap");
    r3dp_sim::episode::record(
        r3dp_sim::Task::PickPlace,
        5,
        r3dp_sim::EnvConfig::default(),
        &file,
        || {},
    )
    .unwrap();
    let ep = r3dp_sim::Episode::read(&file).unwrap();
    let ns = Namespace::unique("replay");
    let out = dir.join("out");
    let tau = 4;
    let mut p = Pipeline::start(&ns, "lockstep", tau, &out);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut frames_in = tp
        .subscriber::<r3dp_schemas::FrameHeader>(
            Stream::Frames,
            ReadMode::Queue,
            PortOptions::default().delivery(Delivery::Lossless { depth: 4 }),
        )
        .unwrap();
    let mut taps = Taps::open(&tp);
    p.start_camera_with(
        &ns,
        "lockstep",
        tau,
        &out,
        &[
            "--source",
            "replay",
            "--replay",
            file.to_str().unwrap(),
            "--speed",
            "0",
            "--wait-subscribers",
            "4",
        ],
    );
    let n = ep.frames.len();
    let mut got = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(240);
    let mut seen = Seen::default();
    while got.len() < n && Instant::now() < deadline {
        while let Some(s) = frames_in.try_next().unwrap() {
            got.push((*s.header(), s.payload().to_vec()));
        }
        taps.drain(&mut seen);
        std::thread::sleep(Duration::from_millis(5));
    }
    p.stop();
    assert_eq!(got.len(), n, "every recorded frame arrives");
    for (i, ((h, payload), (_, rh, rp))) in got.iter().zip(&ep.frames).enumerate() {
        assert_eq!(h.frame_id, i as u64);
        assert_eq!(h.intrinsics, rh.intrinsics, "frame {i} K");
        assert_eq!(h.extrinsics, rh.extrinsics, "frame {i} T_cw");
        assert!(
            payload[..rp.len()] == rp[..],
            "frame {i} pixels and proprio"
        );
    }
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn bad_camera_sources_are_clear_errors() {
    let dir = std::env::temp_dir().join(format!("r3dp-badsrc-{}", std::process::id()));
    let paper = dir.join("paper.mcap");
    let config = r3dp_sim::EnvConfig {
        width: 308,
        height: 168,
        ..Default::default()
    };
    r3dp_sim::episode::record(r3dp_sim::Task::PickPlace, 0, config, &paper, || {}).unwrap();
    let bytes = std::fs::read(&paper).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let camera_err = |args: &[&str]| {
        let ns = Namespace::unique("badsrc");
        let out = Command::new(CAMERA)
            .args(["--namespace", ns.as_str()])
            .args(args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?} must fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = camera_err(&["--source", "sim", "--task", "juggle"]);
    assert!(
        e.contains("juggle") && e.contains("pick-place, stack-blocks, handover"),
        "{e}"
    );
    let e = camera_err(&["--source", "replay", "--replay", paper.to_str().unwrap()]);
    assert!(
        e.contains("paper.mcap") && e.contains("308×168") && e.contains("--width 224"),
        "{e}"
    );
    let e = camera_err(&["--source", "replay", "--replay", cut.to_str().unwrap()]);
    assert!(e.contains("cut.mcap") && e.contains("byte offset"), "{e}");
    let e = camera_err(&["--source", "replay"]);
    assert!(e.contains("--replay"), "{e}");
    let _ = std::fs::remove_dir_all(dir);
}

/// Realtime decoupling: with the slow encoder made 2 s slower per encode, the fast path keeps producing
/// an R3DF per frame without stalling, and rebases on each late S3DF (gap larger than τ recorded).
/// (The p99 comparison against the slow encoder switched off is a benchmark, not a timed test.)
#[test]
fn realtime_fast_path_never_waits_for_a_slow_encoder_and_rebases_when_its_feature_arrives() {
    let _one = one_pipeline();
    let (tau, frames) = (4, 80);
    let ns = Namespace::unique("decouple");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut p = Pipeline::start_with(&ns, "realtime", tau, &out, &["--extra-delay-ms", "2000"]);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open_with(&tp, None);
    p.start_camera(&ns, "realtime", tau, &out, frames);
    let seen = taps.collect_until(Duration::from_secs(120), |s| {
        s.r3df_key.contains_key(&(frames - 1))
    });
    let stdout = p.stop();
    let _ = std::fs::remove_dir_all(&out);
    // Every frame yields an R3DF, unless the queue in front of the fast encoder overflowed while the
    // two cores were busy — and then it is counted, never silent.
    let dropped: u64 = stdout["fast-encoder"]
        .rsplit("frames dropped ")
        .next()
        .and_then(|t| t.trim().parse().ok())
        .unwrap_or_else(|| panic!("no drop count in {:?}", stdout["fast-encoder"]));
    let missing: Vec<u64> = (0..frames)
        .filter(|i| !seen.r3df_key.contains_key(i))
        .collect();
    eprintln!(
        "decoupling: {} R3DF, {dropped} counted drops",
        seen.r3df_key.len()
    );
    assert_eq!(
        missing.len() as u64,
        dropped,
        "R3DF missing for {missing:?}, fast encoder counted {dropped} drops"
    );
    // The fast path did not stall on the 2 s encodes.
    let worst = seen.r3df_at.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    assert!(
        worst < Duration::from_millis(2000),
        "R3DF stream stalled for {worst:?}"
    );
    // It rebased on late S3DFs: key frames are multiples of τ, and some R3DFs are far from theirs.
    let keys: Vec<(u64, u64)> = seen
        .r3df_key
        .iter()
        .map(|(&id, k)| (id, k[0]))
        .filter(|(_, k)| *k != u64::MAX)
        .collect();
    assert!(!keys.is_empty(), "the fast encoder never rebased");
    assert!(keys.iter().all(|(_, k)| k % tau == 0), "{keys:?}");
    let distinct: std::collections::BTreeSet<u64> = keys.iter().map(|(_, k)| *k).collect();
    assert!(distinct.len() >= 2, "only one rebase: {distinct:?}");
    assert!(
        keys.iter().any(|(id, k)| id - k > tau),
        "no R3DF more than τ frames after its key frame: the slow encoder was not late"
    );
}

/// Killing the slow encoder leaves the fast path running on its own predictions; a restarted slow
/// encoder (same namespace, no manual clean-up) makes the fast encoder rebase again.
#[test]
fn fast_path_survives_the_slow_encoder_dying_and_rebases_after_its_restart() {
    let _one = one_pipeline();
    let tau = 4;
    let ns = Namespace::unique("slowfault");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut p = Pipeline::start(&ns, "realtime", tau, &out);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open_with(&tp, None);
    p.start_camera(&ns, "realtime", tau, &out, 0);
    let first = taps.collect_until(Duration::from_secs(60), |s| {
        s.r3df_key.values().any(|k| k[0] != u64::MAX && k[0] >= 8)
    });
    let key_before = first
        .r3df_key
        .values()
        .filter_map(|k| (k[0] != u64::MAX).then_some(k[0]))
        .max()
        .expect("rebased before the kill");
    let (_, mut slow) = p.services.remove(0);
    slow.kill(); // SIGKILL: no clean-up
    let last_before = *first.r3df_key.keys().last().unwrap();
    let during = taps.collect_until(Duration::from_secs(60), |s| s.r3df_key.len() >= 20);
    assert!(
        during.r3df_key.len() >= 20,
        "fast path stopped with the slow encoder"
    );
    assert!(during.r3df_key.keys().all(|&id| id > last_before));
    // S3DFs already in flight when it died may still land; after that the key frame stays put.
    let late: Vec<u64> = during
        .r3df_key
        .values()
        .rev()
        .take(10)
        .map(|k| k[0])
        .collect();
    let stuck = late[0];
    assert!(
        stuck >= key_before,
        "key frame went back from {key_before} to {stuck}"
    );
    assert!(
        late.iter().all(|&k| k == stuck),
        "new key frames without a slow encoder: {late:?}"
    );
    let mut restarted = ChildGuard::spawn(command(SLOW, &ns, "realtime", tau, &out, &[]));
    restarted.wait_for_line("ready", Duration::from_secs(120));
    let after = taps.collect_until(Duration::from_secs(60), |s| {
        s.r3df_key
            .values()
            .any(|k| k[0] != u64::MAX && k[0] > stuck)
    });
    assert!(
        after
            .r3df_key
            .values()
            .any(|k| k[0] != u64::MAX && k[0] > stuck),
        "no rebase after the restart"
    );
    p.services.insert(0, ("slow-encoder", restarted));
    p.stop();
    let _ = std::fs::remove_dir_all(&out);
}

/// Naive mode (DP+VGGT): VGGT on every frame, no TFPNet — every R3DF is its own frame's S3DF.
#[test]
fn naive_mode_runs_vggt_on_every_frame_through_the_same_services() {
    let _one = one_pipeline();
    let frames = 12;
    let ns = Namespace::unique("naive");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut p = Pipeline::start(&ns, "naive", 8, &out);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open(&tp);
    p.start_camera(&ns, "naive", 8, &out, frames);
    let seen = taps.collect(frames, Duration::from_secs(120));
    p.stop();
    let _ = std::fs::remove_dir_all(&out);
    assert_eq!(seen.actions.len() as u64, frames);
    for (id, keys) in &seen.r3df_key {
        assert_eq!(keys, &vec![*id], "frame {id}");
    }
}

/// The paper's in-line placement: no slow-encoder process; the fast encoder runs VGGT itself on
/// each key frame (ids ≡ 0 mod τ) and TFPNet on the frames between.
#[test]
fn inline_mode_encodes_key_frames_inside_the_fast_encoder_without_a_slow_process() {
    let _one = one_pipeline();
    let (frames, tau) = (16, 4);
    let ns = Namespace::unique("inline");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut services = Vec::new();
    for (name, bin) in [("fast-encoder", FAST), ("fuser", FUSER), ("policy", POLICY)] {
        services.push((
            name,
            ChildGuard::spawn(command(bin, &ns, "inline", tau, &out, &[])),
        ));
    }
    for (_, s) in &mut services {
        s.wait_for_line("ready", Duration::from_secs(120));
    }
    let mut p = Pipeline {
        services,
        camera: None,
    };
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open_with(&tp, None);
    p.start_camera_with(
        &ns,
        "inline",
        tau,
        &out,
        &["--frames", &frames.to_string(), "--wait-subscribers", "2"],
    );
    let seen = taps.collect_until(Duration::from_secs(120), |s| {
        s.r3df_key.keys().any(|&id| id == frames - 1)
    });
    let stdout = p.stop();
    let _ = std::fs::remove_dir_all(&out);
    assert!(
        seen.r3df_key.len() as u64 >= frames / 2,
        "only {} of {frames} R3DFs",
        seen.r3df_key.len()
    );
    for (&id, keys) in &seen.r3df_key {
        assert_eq!(keys.len(), 1, "frame {id}: R3DF count");
        let key = keys[0];
        assert!(key <= id && key % tau == 0, "frame {id}: key frame {key}");
        if id % tau == 0 {
            assert_eq!(key, id, "a key frame's own VGGT feature is its R3DF");
        }
    }
    assert!(
        stdout["fast-encoder"].contains("rebased"),
        "{}",
        stdout["fast-encoder"]
    );

    // A slow encoder does not belong in an in-line pipeline: a clear error, exit 1.
    let slow = command(SLOW, &ns, "inline", tau, &out, &[])
        .output()
        .expect("running slow-encoder");
    assert_eq!(slow.status.code(), Some(1));
    let err = String::from_utf8_lossy(&slow.stderr);
    assert!(err.contains("--mode inline"), "{err}");
}

/// A frame that does not fit the loaded models is rejected with a logged error and a counter; the
/// services keep running and process the frames after it. Every service heartbeats meanwhile.
#[test]
fn a_frame_with_the_wrong_view_count_is_rejected_and_the_services_keep_running() {
    let _one = one_pipeline();
    use r3dp_schemas::{FrameHeader, WireHeader};
    let ns = Namespace::unique("badframe");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let p = Pipeline::start(&ns, "realtime", 1000, &out);
    let tp = Transport::new(&ns, "test-camera").unwrap();
    let mut taps = Taps::open_with(&tp, None);
    let good = r3dp_transport::pattern::frame_header(0, 2, 126, 224, 10);
    let bytes = good.payload_bytes().unwrap();
    let mut cam = tp
        .publisher::<FrameHeader>(Stream::Frames, PortOptions::new(bytes))
        .unwrap();
    assert!(
        cam.wait_for_subscribers(3, Duration::from_secs(60))
            .unwrap()
    );
    let mut seen = Seen::default();
    for id in 0..10u64 {
        let views = if id == 5 { 1 } else { 2 };
        let mut h = r3dp_transport::pattern::frame_header(id, views, 126, 224, 10);
        h.t_capture_ns = r3dp_schemas::clock::monotonic_ns();
        let n = h.payload_bytes().unwrap();
        cam.send_copy(h, &vec![100u8; n]).unwrap();
        let t = Instant::now();
        while t.elapsed() < Duration::from_millis(100) {
            taps.drain(&mut seen);
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let deadline = Instant::now() + Duration::from_secs(60);
    while !seen.r3df_key.contains_key(&9) && Instant::now() < deadline {
        taps.drain(&mut seen);
        std::thread::sleep(Duration::from_millis(5));
    }
    for stage in ["slow_encoder", "fast_encoder", "fuser", "policy"] {
        let beat = std::fs::read_to_string(out.join("health").join(format!("{stage}.json")))
            .unwrap_or_else(|e| panic!("{stage} heartbeat: {e}"));
        assert!(beat.contains("\"pid\""), "{beat}");
    }
    let stdout = p.stop();
    let _ = std::fs::remove_dir_all(&out);
    let ids: Vec<u64> = seen.r3df_key.keys().copied().collect();
    assert_eq!(
        ids,
        vec![0, 1, 2, 3, 4, 6, 7, 8, 9],
        "the bad frame 5 is skipped, the rest processed"
    );
    assert!(
        stdout["fast-encoder"].contains("rejected 1"),
        "{}",
        stdout["fast-encoder"]
    );
    assert!(
        stdout["fuser"].contains("rejected 1"),
        "{}",
        stdout["fuser"]
    );
}
