//! The five service processes on synthetic frames with the CPU presets (random weights), each test in
//! its own iceoryx2 namespace.

use r3dp_schemas::{ActionChunkHeader, Delivery, Namespace, Stream, TensorHeader};
use r3dp_tests::ChildGuard;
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
        let mut services = Vec::new();
        for (name, bin) in [
            ("slow-encoder", SLOW),
            ("fast-encoder", FAST),
            ("fuser", FUSER),
            ("policy", POLICY),
        ] {
            services.push((
                name,
                ChildGuard::spawn(command(bin, ns, mode, tau, out, &[])),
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
        let mut cam = ChildGuard::spawn(command(
            CAMERA,
            ns,
            mode,
            tau,
            out,
            &["--frames", &frames.to_string()],
        ));
        cam.wait_for_line("ready", Duration::from_secs(120));
        self.camera = Some(cam);
    }

    /// SIGTERM to every process; each must exit cleanly within 2 s.
    fn stop(mut self) {
        let mut all: Vec<(&str, ChildGuard)> = self.services.drain(..).collect();
        if let Some(c) = self.camera.take() {
            all.push(("camera", c));
        }
        for (_, c) in &all {
            c.signal(libc::SIGTERM);
        }
        for (name, c) in &mut all {
            let status = c
                .wait_timeout(Duration::from_secs(2))
                .unwrap_or_else(|| panic!("{name} still running 2 s after SIGTERM"));
            assert!(status.success(), "{name} exited with {status:?}");
        }
    }
}

/// What the test process sees on the output streams, by frame id.
#[derive(Default)]
struct Seen {
    r3df_key: BTreeMap<u64, Vec<u64>>,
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
        let o = PortOptions::default().delivery(Delivery::Lossless { depth: 4 });
        let mut t = Self {
            r3df: tp.subscriber(Stream::R3df, ReadMode::Queue, o).unwrap(),
            fused: tp.subscriber(Stream::Fused, ReadMode::Queue, o).unwrap(),
            actions: tp.subscriber(Stream::Actions, ReadMode::Queue, o).unwrap(),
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
        let mut seen = Seen::default();
        let deadline = Instant::now() + timeout;
        while (seen.actions.len() as u64) < n && Instant::now() < deadline {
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
        assert_eq!(seen.actions[&id][0].len(), 8 * 14 * 4);
    }
}

#[test]
fn two_lockstep_runs_give_bit_identical_action_chunks() {
    let a = run_lockstep("determ-a", 24, 4);
    let b = run_lockstep("determ-b", 24, 4);
    assert_eq!(a.actions.len(), 24);
    assert_eq!(a.actions, b.actions);
}

#[test]
fn a_camera_source_that_does_not_exist_yet_is_a_clear_error() {
    let ns = Namespace::unique("nosim");
    let out = Command::new(CAMERA)
        .args(["--namespace", ns.as_str(), "--source", "sim"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("not implemented yet") && err.contains("issue #5"),
        "{err}"
    );
}
