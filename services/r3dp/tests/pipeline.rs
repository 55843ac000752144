//! The five service processes on synthetic frames with the CPU presets (random weights), each test in
//! its own iceoryx2 namespace.

use r3dp_schemas::{ActionChunkHeader, Delivery, Namespace, Stream, TensorHeader};
use r3dp_tests::{ChildGuard, one_pipeline};
use r3dp_transport::{PortOptions, ReadMode, Subscriber, Transport};
use std::collections::BTreeMap;
use std::process::Command;
use std::time::{Duration, Instant};

const R3DP: &str = env!("CARGO_BIN_EXE_r3dp");

struct Pipeline {
    services: Vec<(&'static str, ChildGuard)>,
    camera: Option<ChildGuard>,
}

/// The settings a test pipeline runs with: the synthetic camera at 20 Hz unless `extra` says
/// otherwise. Camera-source flags in `extra` (`--source`, `--task`, `--replay`, `--speed`) become
/// `[pipeline.camera]` keys; the rest are the service's own options.
fn settings(
    ns: &Namespace,
    mode: &str,
    tau: u64,
    out: &std::path::Path,
    extra: &[&str],
) -> (r3dp_settings::Pipeline, Vec<String>) {
    let mut p = r3dp_settings::Pipeline {
        namespace: ns.to_string(),
        mode: <r3dp_settings::Mode as clap::ValueEnum>::from_str(mode, false).unwrap(),
        tau,
        rate_hz: 20.0,
        out: out.to_owned(),
        ..Default::default()
    };
    p.camera.source = r3dp_settings::Source::Synthetic;
    let mut rest = Vec::new();
    let mut it = extra.iter();
    while let Some(&a) = it.next() {
        let mut value = || it.next().map(|v| v.to_string()).unwrap_or_default();
        match a {
            "--source" => {
                p.camera.source =
                    <r3dp_settings::Source as clap::ValueEnum>::from_str(&value(), false).unwrap()
            }
            "--task" => p.camera.task = value(),
            "--replay" => p.camera.replay = Some(value().into()),
            "--speed" => p.camera.speed = value().parse().unwrap(),
            "--sim-seed" => p.camera.sim_seed = value().parse().unwrap(),
            "--bundle" => p.models.bundle = Some(value().into()),
            "--n-action-steps" => p.n_action_steps = value().parse().unwrap(),
            "--rate-hz" => p.rate_hz = value().parse().unwrap(),
            "--rebase-max-age" => p.rebase_max_age = value().parse().unwrap(),
            "--execution" => {
                p.execution =
                    <r3dp_settings::Execution as clap::ValueEnum>::from_str(&value(), false)
                        .unwrap()
            }
            other => rest.push(other.to_owned()),
        }
    }
    (p, rest)
}

/// `r3dp <service> --config <written config> <service options>`, one thread per process.
fn command(
    service: &str,
    ns: &Namespace,
    mode: &str,
    tau: u64,
    out: &std::path::Path,
    extra: &[&str],
) -> Command {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let (p, rest) = settings(ns, mode, tau, out, extra);
    std::fs::create_dir_all(out).unwrap();
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let file = out.join(format!("{service}-{n}.toml"));
    std::fs::write(&file, p.to_toml()).unwrap();
    let mut c = Command::new(R3DP);
    c.arg(service)
        .arg("--config")
        .arg(&file)
        .args(rest)
        // Five processes share two cores: one thread each.
        .env("RAYON_NUM_THREADS", "1")
        .env("CANDLE_NUM_THREADS", "1");
    c
}

/// A service's histogram file: `<out>/<node>/<metric name>.json`.
fn histograms(out: &std::path::Path, stage: r3dp_schemas::Stage) -> std::path::PathBuf {
    out.join(stage.service_name())
        .join(format!("{}.json", stage.metric_name()))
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
        Self::start_all(ns, mode, tau, out, &[], slow_extra)
    }

    /// As `start`, with settings flags (`--bundle`, `--execution`, …) for every service and extra
    /// arguments for the slow encoder.
    fn start_all(
        ns: &Namespace,
        mode: &str,
        tau: u64,
        out: &std::path::Path,
        common: &[&str],
        slow_extra: &[&str],
    ) -> Self {
        let mut services = Vec::new();
        for name in ["slow-encoder", "fast-encoder", "fuser", "policy"] {
            let mut extra = common.to_vec();
            if name == "slow-encoder" {
                extra.extend_from_slice(slow_extra);
            }
            services.push((
                name,
                ChildGuard::spawn(command(name, ns, mode, tau, out, &extra)),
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
        let mut cam = ChildGuard::spawn(command("camera", ns, mode, tau, out, args));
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
    /// Values of the R3DFs of key frames (their own S3DF, unless TFPNet ran).
    key_r3df: BTreeMap<u64, Vec<f32>>,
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
            let h = s.header();
            seen.r3df_key
                .entry(h.source_frame_id)
                .or_default()
                .push(h.keyframe_id);
            if h.source_frame_id == h.keyframe_id {
                seen.key_r3df
                    .insert(h.source_frame_id, s.payload_f32().unwrap().to_vec());
            }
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

/// The camera's frames as the test sees them (lossless: the camera waits for it too, so pass
/// `--wait-subscribers 4`).
fn frames_tap(tp: &Transport) -> Subscriber<r3dp_schemas::FrameHeader> {
    tp.subscriber(
        Stream::Frames,
        ReadMode::Queue,
        PortOptions::default().delivery(Delivery::Lossless { depth: 4 }),
    )
    .unwrap()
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
    for stage in r3dp_schemas::Stage::ALL {
        assert!(
            histograms(&out, stage).exists(),
            "{stage:?} wrote no latency histograms"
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

/// A lockstep run with the simulator camera: the chunks seen and the camera's last line.
fn run_sim_loop(tag: &str, frames: u64, tau: u64, slow_extra: &[&str]) -> (Seen, String) {
    let ns = Namespace::unique(tag);
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut p = Pipeline::start_with(&ns, "lockstep", tau, &out, slow_extra);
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
    let seen = taps.collect(frames, Duration::from_secs(300));
    let mut stdout = p.stop();
    let _ = std::fs::remove_dir_all(out);
    let cam = stdout.remove("camera").unwrap();
    let line = cam
        .lines()
        .find(|l| l.starts_with("sent "))
        .unwrap_or_else(|| panic!("no camera report in: {cam}"))
        .to_owned();
    (seen, line)
}

/// The number just before `label` in `line`.
fn count_before(line: &str, label: &str) -> u64 {
    let head = line
        .split(label)
        .next()
        .filter(|h| h.len() < line.len())
        .unwrap_or_else(|| panic!("no {label:?} in: {line}"));
    head.split_whitespace()
        .last()
        .and_then(|n| n.trim_start_matches(['(', ',']).parse().ok())
        .unwrap_or_else(|| panic!("no count before {label:?} in: {line}"))
}

/// The simulator camera closes the loop on simulated time: every transition applies the chunk of
/// the frame before it (random weights, so the arms wander), none holds pose, and every frame yields
/// one chunk — however slow the pipeline is.
#[test]
fn the_simulator_camera_closes_the_loop_through_the_pipeline() {
    let _one = one_pipeline();
    let (frames, tau) = (40, 4);
    let (seen, cam) = run_sim_loop("simloop", frames, tau, &[]);
    assert_eq!(seen.actions.len() as u64, frames, "one chunk per frame");
    assert!(cam.contains("simulator stack-blocks"), "{cam}");
    assert_eq!(
        count_before(&cam, "policy steps applied"),
        frames - 1,
        "{cam}"
    );
    assert_eq!(count_before(&cam, "periods held pose"), 0, "{cam}");
    assert_eq!(count_before(&cam, "chunks"), frames, "{cam}");
}

/// Simulated time makes a lockstep closed loop independent of speed: the same run with the slow
/// encoder 300 ms slower per encode renders bit-identical frames and gets bit-identical chunks.
#[test]
fn a_lockstep_simulator_run_is_bit_identical_when_a_service_is_slower() {
    let _one = one_pipeline();
    let (frames, tau) = (12, 2);
    let (a, cam_a) = run_sim_loop("simdet-a", frames, tau, &[]);
    let (b, cam_b) = run_sim_loop("simdet-b", frames, tau, &["--extra-delay-ms", "300"]);
    assert_eq!(a.actions.len() as u64, frames);
    assert_eq!(a.actions, b.actions, "action chunks");
    let digest = |l: &str| l.split("digest ").nth(1).map(|d| d[..16].to_owned());
    assert!(digest(&cam_a).is_some(), "{cam_a}");
    assert_eq!(
        digest(&cam_a),
        digest(&cam_b),
        "rendered frames:\n{cam_a}\n{cam_b}"
    );
}

/// The shipped R3DP policy bundle (policy, teacher and TFPNet in `checkpoints/`).
const BUNDLE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../checkpoints/policy-r3dp-pick-place.safetensors"
);

/// Settings flags that serve [`BUNDLE`] as the default demo does: chunk execution, the simulator
/// camera on pick-place from the first held-out seed.
const BUNDLE_ON_SIM: [&str; 10] = [
    "--bundle",
    BUNDLE,
    "--execution",
    "chunk",
    "--source",
    "sim",
    "--task",
    "pick-place",
    "--sim-seed",
    "100000",
];

/// The shipped bundle through the five processes with chunk execution on simulated time: one
/// observation frame per chunk, all `n_action_steps` of whose steps are executed (none stale, no
/// period without a step), and key frames every τ observations *of each episode* — they restart at
/// the reset, so every R3DF derives from an S3DF of its own episode. At the trained 8 steps and at
/// the default's 4: 17 and 33 observations are 128 control steps, more than pick-place's 120-step
/// limit, so each run crosses a reset whether the policy succeeds or not.
#[test]
fn the_trained_bundle_executes_chunks_and_restarts_key_frames_at_every_episode() {
    let _one = one_pipeline();
    for (steps, frames) in [(8u64, 17u64), (4, 33)] {
        trained_bundle_in_chunks(steps, frames, 4);
    }
}

/// One lockstep run of [`the_trained_bundle_executes_chunks_and_restarts_key_frames_at_every_episode`]:
/// `frames` observations, `steps` executed per chunk, key frames every `tau`.
fn trained_bundle_in_chunks(steps: u64, frames: u64, tau: u64) {
    let ns = Namespace::unique("bundle");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let n_steps = steps.to_string();
    let mut common = BUNDLE_ON_SIM.to_vec();
    common.extend(["--n-action-steps", n_steps.as_str()]);
    let mut p = Pipeline::start_all(&ns, "lockstep", tau, &out, &common, &[]);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut frames_in = frames_tap(&tp);
    let mut taps = Taps::open(&tp);
    let n = frames.to_string();
    let mut cam_args = common.clone();
    cam_args.extend(["--frames", n.as_str(), "--wait-subscribers", "4"]);
    p.start_camera_with(&ns, "lockstep", tau, &out, &cam_args);
    let mut episode_frame = BTreeMap::new();
    let mut seen = Seen::default();
    let deadline = Instant::now() + Duration::from_secs(300);
    while (seen.actions.len() as u64) < frames && Instant::now() < deadline {
        while let Some(s) = frames_in.try_next().unwrap() {
            episode_frame.insert(s.header().frame_id, u64::from(s.header().episode_frame));
        }
        taps.drain(&mut seen);
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(300));
    taps.drain(&mut seen);
    let mut stdout = p.stop();
    let _ = std::fs::remove_dir_all(&out);
    let ids: Vec<u64> = (0..frames).collect();
    assert_eq!(seen.actions.keys().copied().collect::<Vec<_>>(), ids);
    assert_eq!(episode_frame.keys().copied().collect::<Vec<_>>(), ids);
    let resets: Vec<u64> = ids
        .iter()
        .copied()
        .filter(|&id| id > 0 && episode_frame[&id] == 0)
        .collect();
    assert!(
        !resets.is_empty(),
        "{steps} steps: no episode ended in {} steps",
        steps * (frames - 1)
    );
    for id in ids {
        let ef = episode_frame[&id];
        let start = id - ef;
        assert_eq!(seen.r3df_key[&id].len(), 1, "frame {id}: R3DF count");
        assert_eq!(
            seen.r3df_key[&id][0],
            start + ef - ef % tau,
            "{steps} steps: frame {id} (frame {ef} of the episode from {start}): key frame"
        );
    }
    let cam = stdout.remove("camera").unwrap();
    let line = cam
        .lines()
        .find(|l| l.starts_with("sent "))
        .unwrap_or_else(|| panic!("no camera report in: {cam}"));
    let chunks = count_before(line, "chunks");
    assert_eq!(chunks, frames, "{line}");
    assert_eq!(count_before(line, "frames without a chunk"), 0, "{line}");
    assert_eq!(
        count_before(line, "steps executed"),
        steps * chunks,
        "{line}"
    );
    assert_eq!(count_before(line, "stale steps"), 0, "{line}");
    assert_eq!(count_before(line, "periods held pose"), 0, "{line}");
    // Every executed chunk runs its `steps` periods, except that an episode's end cuts its chunk
    // short (by at most `steps − 1`).
    let ended = count_before(line, "episodes ended");
    assert!(ended as usize >= resets.len(), "{line}");
    let applied = count_before(line, "policy steps applied");
    let full = steps * (frames - 1);
    assert!(
        applied <= full && applied + (steps - 1) * ended >= full,
        "{applied} steps for {} executed chunks of {steps}, {ended} episodes ended: {line}",
        frames - 1
    );
}

/// Realtime, as the default demo runs: the fast encoder waits at every episode's first frame for an
/// S3DF of that episode — the slow encoder's key frame is that very frame — so no R3DF of an episode
/// derives from the previous episode's feature (#18).
#[test]
fn in_realtime_every_episode_starts_from_the_s3df_of_its_first_frame() {
    let _one = one_pipeline();
    let tau = 8u64;
    let ns = Namespace::unique("rtepisodes");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let common = BUNDLE_ON_SIM;
    let mut p = Pipeline::start_all(&ns, "realtime", tau, &out, &common, &[]);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut frames_in: Subscriber<r3dp_schemas::FrameHeader> = tp
        .subscriber(
            Stream::Frames,
            ReadMode::Queue,
            PortOptions::default().delivery(Stream::Frames.realtime_delivery()),
        )
        .unwrap();
    let mut taps = Taps::open_with(&tp, None);
    let mut cam_args = common.to_vec();
    cam_args.extend(["--episodes", "2", "--wait-subscribers", "4"]);
    p.start_camera_with(&ns, "realtime", tau, &out, &cam_args);
    let mut starts = Vec::new();
    let mut seen = Seen::default();
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut cam = p.camera.take().unwrap();
    while Instant::now() < deadline {
        while let Some(s) = frames_in.try_next().unwrap() {
            if s.header().episode_frame == 0 {
                starts.push(s.header().frame_id);
            }
        }
        taps.drain(&mut seen);
        if cam.wait_timeout(Duration::from_millis(5)).is_some() {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    taps.drain(&mut seen);
    let camera = cam.rest_of_stdout();
    // The camera has exited (and been reaped): stop the others.
    let stdout = p.stop();
    let _ = std::fs::remove_dir_all(&out);
    assert!(
        starts.len() >= 2,
        "episode starts seen: {starts:?}\n{camera}"
    );
    for id in &starts {
        let keys = seen
            .r3df_key
            .get(id)
            .unwrap_or_else(|| panic!("no R3DF of episode start {id} (starts {starts:?})"));
        assert_eq!(keys, &vec![*id], "episode start {id}: its R3DF's key frame");
    }
    assert_eq!(
        count_before(&stdout["fast-encoder"], "episode starts without an S3DF"),
        0,
        "{}",
        stdout["fast-encoder"]
    );
}

/// A bundle that does not fit the config is refused by `r3dp check` and by a service at start-up
/// with the same `key: message`, before anything runs.
#[test]
fn a_bundle_that_does_not_fit_is_refused_by_check_and_by_the_services_alike() {
    let dir = std::env::temp_dir().join(format!("r3dp-bundle-misfit-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let text = include_str!("../../../configs/default.toml")
        .replace("mode = \"realtime\"", "mode = \"naive\"")
        .replace(
            "bundle = \"../checkpoints/policy-r3dp-pick-place.safetensors\"",
            &format!("bundle = {BUNDLE:?}"),
        );
    assert!(
        text.contains(BUNDLE),
        "the default config names the shipped bundle"
    );
    let file = dir.join("misfit.toml");
    std::fs::write(&file, text).unwrap();
    let message = |stderr: &[u8]| -> String {
        let s = String::from_utf8_lossy(stderr);
        s.lines()
            .find_map(|l| l.split_once("pipeline.mode: ").map(|(_, m)| m.to_owned()))
            .unwrap_or_else(|| panic!("no pipeline.mode error in: {s}"))
    };
    let check = Command::new(R3DP).arg("check").arg(&file).output().unwrap();
    assert_eq!(check.status.code(), Some(2), "{check:?}");
    let want = message(&check.stderr);
    assert!(want.contains("the bundle's policy is r3dp"), "{want}");
    for service in ["fuser", "policy"] {
        let o = Command::new(R3DP)
            .args([service, "--config"])
            .arg(&file)
            .output()
            .unwrap();
        assert!(
            !o.status.success(),
            "{service} started with a misfit bundle"
        );
        assert_eq!(message(&o.stderr), want, "{service}");
    }
    let _ = std::fs::remove_dir_all(dir);
}

/// A scripted-expert pick-place episode of `seed` recorded to `path`.
fn record_pick_place(seed: u64, config: r3dp_sim::EnvConfig, path: &std::path::Path) {
    r3dp_sim::episode::record(r3dp_sim::Task::PickPlace, seed, config, None, path, || {}).unwrap();
}

/// Replay publishes the recorded frames bit for bit (pixels, K, T_cw, proprio), ids consecutive.
#[test]
fn replaying_a_recording_publishes_its_frames_bit_exact() {
    let _one = one_pipeline();
    let dir = std::env::temp_dir().join(format!("r3dp-replay-{}", std::process::id()));
    let file = dir.join("ep.mcap");
    record_pick_place(5, r3dp_sim::EnvConfig::default(), &file);
    let ep = r3dp_sim::Episode::read(&file).unwrap();
    let ns = Namespace::unique("replay");
    let out = dir.join("out");
    let tau = 4;
    let mut p = Pipeline::start(&ns, "lockstep", tau, &out);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut frames_in = frames_tap(&tp);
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
    record_pick_place(0, config, &paper);
    // A truncated recording at the pipeline's own resolution: its first frame fits, so the cut is
    // found when the camera reads the file.
    let fits = dir.join("fits.mcap");
    record_pick_place(0, r3dp_sim::EnvConfig::default(), &fits);
    let bytes = std::fs::read(&fits).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let camera_err = |args: &[&str]| {
        let ns = Namespace::unique("badsrc");
        let out = command("camera", &ns, "realtime", 8, &dir.join("out"), args)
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
        e.contains("paper.mcap") && e.contains("308×168") && e.contains("pipeline.camera.replay"),
        "{e}"
    );
    let e = camera_err(&["--source", "replay", "--replay", cut.to_str().unwrap()]);
    assert!(e.contains("cut.mcap") && e.contains("byte offset"), "{e}");
    let e = camera_err(&["--source", "replay"]);
    assert!(e.contains("pipeline.camera.replay"), "{e}");
    let _ = std::fs::remove_dir_all(dir);
}

/// Realtime decoupling: with the slow encoder made 2 s slower per encode, the fast path keeps producing
/// an R3DF per frame without stalling, and rebases on each late S3DF (gap larger than τ recorded).
/// (The p99 comparison against the slow encoder switched off is a benchmark, not a timed test.)
#[test]
fn realtime_fast_path_never_waits_for_a_slow_encoder_and_rebases_when_its_feature_arrives() {
    let _one = one_pipeline();
    // 5 Hz and 2 s encodes of the newest frame: each S3DF arrives ~10 frames after its frame, within
    // the replay bound.
    let (tau, frames, max_age) = (4, 40, 64u64);
    let ns = Namespace::unique("decouple");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let common = ["--rate-hz", "5", "--rebase-max-age", "64"];
    let slow = ["--extra-delay-ms", "2000", "--schedule", "free-running"];
    let mut p = Pipeline::start_all(&ns, "realtime", tau, &out, &common, &slow);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open_with(&tp, None);
    let mut cam_args = common.to_vec();
    let n = frames.to_string();
    cam_args.extend(["--frames", &n]);
    p.start_camera_with(&ns, "realtime", tau, &out, &cam_args);
    let seen = taps.collect_until(Duration::from_secs(120), |s| {
        s.r3df_key.contains_key(&(frames - 1))
    });
    let stdout = p.stop();
    let _ = std::fs::remove_dir_all(&out);
    let fast = &stdout["fast-encoder"];
    // Every frame yields an R3DF, unless the queue in front of the fast encoder overflowed while the
    // two cores were busy — and then it is counted, never silent.
    let dropped = count_after(fast, "frames dropped");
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
    // The fast path did not stall on the 2 s encodes (a replay of ~10 TFPNet passes is not one).
    let worst = seen.r3df_at.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    assert!(
        worst < Duration::from_millis(2000),
        "R3DF stream stalled for {worst:?}"
    );
    // It rebased on late S3DFs by replaying the chain from them: keys move forward, never past
    // their frame, and some R3DFs are far from theirs.
    let keys: Vec<(u64, u64)> = seen
        .r3df_key
        .iter()
        .map(|(&id, k)| (id, k[0]))
        .filter(|(_, k)| *k != u64::MAX)
        .collect();
    assert!(!keys.is_empty(), "the fast encoder never rebased");
    assert!(keys.iter().all(|(id, k)| k <= id), "{keys:?}");
    assert!(keys.windows(2).all(|w| w[0].1 <= w[1].1), "{keys:?}");
    let distinct: std::collections::BTreeSet<u64> = keys.iter().map(|(_, k)| *k).collect();
    assert!(distinct.len() >= 2, "only one rebase: {distinct:?}");
    assert!(
        keys.iter().any(|(id, k)| id - k > tau),
        "no R3DF more than τ frames after its key frame: the slow encoder was not late"
    );
    assert!(count_after(fast, "times (") >= 1, "no late rebase: {fast}");
    assert!(
        keys.iter().all(|(id, k)| id - k <= max_age + tau),
        "{keys:?}"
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
    let mut restarted = ChildGuard::spawn(command("slow-encoder", &ns, "realtime", tau, &out, &[]));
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

/// A camera restarted by the supervisor (`R3DP_GENERATION`, its start count) numbers its frames
/// after every earlier start's, so the fast encoder rebases on the first S3DF of the new start
/// instead of chaining on the old camera's key frame until the new ids pass it (#19).
#[test]
fn after_a_camera_restart_the_fast_encoder_rebases_on_the_new_starts_key_frames() {
    let _one = one_pipeline();
    let tau = 4;
    let ns = Namespace::unique("camrestart");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut p = Pipeline::start(&ns, "realtime", tau, &out);
    let tp = Transport::new(&ns, "test-taps").unwrap();
    let mut taps = Taps::open_with(&tp, None);
    p.start_camera(&ns, "realtime", tau, &out, 40);
    let before = taps.collect_until(Duration::from_secs(60), |s| {
        s.r3df_key.keys().any(|&id| id >= 30)
    });
    let status = p
        .camera
        .take()
        .unwrap()
        .wait_timeout(Duration::from_secs(60))
        .expect("the first camera ends after its 40 frames");
    assert!(status.success(), "first camera: {status:?}");
    let old_key = before
        .r3df_key
        .values()
        .filter_map(|k| (k[0] != u64::MAX).then_some(k[0]))
        .max()
        .expect("rebased during the first start");
    // The second start, as the supervisor launches it.
    let mut cmd = command("camera", &ns, "realtime", tau, &out, &["--frames", "40"]);
    cmd.env(r3dp_schemas::GENERATION_ENV, "1");
    let mut cam = ChildGuard::spawn(cmd);
    cam.wait_for_line("ready", Duration::from_secs(120));
    p.camera = Some(cam);
    let first = r3dp_schemas::first_frame_id(1);
    let after = taps.collect_until(Duration::from_secs(60), |s| {
        s.r3df_key.keys().any(|&id| id >= first + 30)
    });
    let new: Vec<(u64, u64)> = after
        .r3df_key
        .iter()
        .filter(|(id, _)| **id >= first)
        .map(|(&id, k)| (id, k[0]))
        .collect();
    assert!(
        new.len() >= 10,
        "R3DFs of the second start: {new:?} (ids restarted from 0?)"
    );
    // Every R3DF of the new start derives from one of its own key frames (the realtime fast
    // encoder waits for it at the start's first frame), never from the old camera's, and from
    // none after it (an S3DF of a frame still queued waits for that frame) but the start's own,
    // which may be later than its first frame when the fast encoder's queue is behind. (Key
    // frames are episode frames ≡ 0 mod τ; τ divides 2³², so their ids are too.)
    let start_key = new[0].1;
    assert!(
        new.iter().all(|&(id, k)| k != u64::MAX
            && k >= first
            && (k <= id || (k == start_key && id < start_key))
            && k % tau == 0)
            && new.windows(2).all(|w| w[0].1 <= w[1].1),
        "old key frame {old_key}; second start's (frame, key): {new:?}"
    );
    let stdout = p.stop();
    assert_eq!(
        count_before(&stdout["fast-encoder"], "camera restarts"),
        1,
        "{}",
        stdout["fast-encoder"]
    );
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
    // The R3DF is VGGT's S3DF of that very frame, served as the trainer stores it (f16).
    for id in [0, 5] {
        assert_close(&seen.key_r3df[&id], &expected_r3df(&ns, "naive", 8, id), id);
    }
}

/// The number just after `label` in `text`.
fn count_after(text: &str, label: &str) -> u64 {
    text.split(label)
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.trim_end_matches([',', ';']).parse().ok())
        .unwrap_or_else(|| panic!("no count after {label:?} in: {text}"))
}

/// The R3DF a key frame `id` of the synthetic camera is served, computed in this process with the
/// services' models: `G(S3DF, I)` (naive: the S3DF itself), rounded to f16 as the trainer stores it.
fn expected_r3df(ns: &Namespace, mode: &str, tau: u64, id: u64) -> Vec<f32> {
    let (p, _) = settings(ns, mode, tau, std::path::Path::new("/tmp"), &[]);
    let vggt = r3dp_pipeline::models::vggt(&p, None).unwrap();
    let probe = r3dp_transport::pattern::frame_header(0, p.views, p.height, p.width, p.proprio_dim);
    let mut payload = vec![0u8; r3dp_schemas::WireHeader::payload_bytes(&probe).unwrap()];
    let h = r3dp_pipeline::camera::synthetic::frame(&p, id, &mut payload);
    let images = r3dp_pipeline::frame::images(&h, &payload).unwrap();
    let taps = vggt.config().dpt_taps.to_vec();
    let s3df = r3dp_pipeline::models::s3df(&vggt, &images, &taps).unwrap();
    let chain = if r3dp_pipeline::models::runs_tfpnet(&p) {
        let g = r3dp_pipeline::models::tfpnet(&p, None).unwrap();
        g.forward(&s3df, &images).unwrap()
    } else {
        s3df
    };
    r3dp_models::afsc::as_trained(&chain)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Equal up to float reordering (the services and this process may split work differently) and
/// the f16 rounding that reordering can flip (one f16 step, < 1e-3 of the value).
fn assert_close(got: &[f32], want: &[f32], id: u64) {
    assert_eq!(got.len(), want.len(), "frame {id}: feature size");
    let scale = want.iter().fold(1f32, |m, x| m.max(x.abs()));
    let worst = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(
        worst <= 1e-3 * scale,
        "frame {id}: R3DF differs from the expected one by {worst} (scale {scale})"
    );
}

/// The paper's in-line placement: no slow-encoder process; the fast encoder runs VGGT itself on
/// each key frame (ids ≡ 0 mod τ), serving `G(S3DF, I)` as training does, and TFPNet on the frames
/// between.
#[test]
fn inline_mode_encodes_key_frames_inside_the_fast_encoder_without_a_slow_process() {
    let _one = one_pipeline();
    let (frames, tau) = (16, 4);
    let ns = Namespace::unique("inline");
    let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
    let mut services = Vec::new();
    for name in ["fast-encoder", "fuser", "policy"] {
        services.push((
            name,
            ChildGuard::spawn(command(name, &ns, "inline", tau, &out, &[])),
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
    // Realtime delivery may drop frames before a busy fast encoder, but never silently.
    let fast = &stdout["fast-encoder"];
    let dropped = count_after(fast, "frames dropped");
    assert_eq!(
        seen.r3df_key.len() as u64 + dropped,
        frames,
        "every frame yields an R3DF or is counted as dropped: {fast}"
    );
    let keys_seen = seen.r3df_key.keys().filter(|&&id| id % tau == 0).count() as u64;
    assert!(keys_seen >= 1, "no key frame processed: {fast}");
    assert_eq!(count_after(fast, "rebased"), keys_seen, "{fast}");
    // A key frame is served G(S3DF, I_k), as training computes it, not the S3DF itself.
    for (&id, r3df) in &seen.key_r3df {
        assert_close(r3df, &expected_r3df(&ns, "inline", tau, id), id);
    }
    for (&id, keys) in &seen.r3df_key {
        assert_eq!(keys.len(), 1, "frame {id}: R3DF count");
        let key = keys[0];
        assert!(key <= id && key % tau == 0, "frame {id}: key frame {key}");
        if id % tau == 0 {
            assert_eq!(key, id, "a key frame's chain is rooted on its own S3DF");
        }
    }

    // A slow encoder does not belong in an in-line pipeline: a clear error, exit 1.
    let slow = command("slow-encoder", &ns, "inline", tau, &out, &[])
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
        let node = stage.replace('_', "-");
        let beat = r3dp_telemetry::Heartbeat::read(
            &out.join(node).join("health").join(format!("{stage}.json")),
        )
        .unwrap_or_else(|e| panic!("{stage} heartbeat: {e}"));
        assert_eq!(beat.stage, stage);
        assert!(beat.pid > 0 && beat.t_ns > 0, "{beat:?}");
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

/// The R3DFs a fast encoder published, by frame: its key frame and its values.
fn collect_r3dfs(
    sub: &mut Subscriber<TensorHeader>,
    until_id: u64,
    timeout: Duration,
) -> BTreeMap<u64, (u64, Vec<f32>)> {
    let mut got = BTreeMap::new();
    let deadline = Instant::now() + timeout;
    while !got.contains_key(&until_id) && Instant::now() < deadline {
        while let Some(s) = sub.try_next().unwrap() {
            let h = s.header();
            let prev = got.insert(
                h.source_frame_id,
                (h.keyframe_id, s.payload_f32().unwrap().to_vec()),
            );
            assert!(prev.is_none(), "two R3DFs of frame {}", h.source_frame_id);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    got
}

/// Every mode serves exactly the features of the AFSC core (`r3dp_models::afsc`), re-run in this
/// process on the same synthetic frames with the services' models: lockstep and inline with each
/// key frame's S3DF on time (the in-process chain of training and `r3dp eval policy`), realtime with
/// a slow encoder that makes S3DFs arrive several frames late, each delivered to the re-run core
/// where the R3DF stream shows it was used (the key changing to `k` at frame `j`: S3DF_k before
/// `j`). Bit-exact: one thread here and in the services.
#[test]
fn every_mode_serves_exactly_the_features_the_afsc_core_computes() {
    use r3dp_models::afsc::{self, Afsc, Made, Obs};
    let _one = one_pipeline();
    // The in-process models on one thread, as the services (read on each call by candle).
    // SAFETY: the other tests of this binary only read the variable, and `one_pipeline` runs them
    // one at a time.
    unsafe {
        std::env::set_var("RAYON_NUM_THREADS", "1");
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    let tau = 4u64;
    let common = ["--rate-hz", "5", "--rebase-max-age", "64"];
    for (mode, frames, slow_extra) in [
        ("lockstep", 13u64, &[][..]),
        ("inline", 13, &[][..]),
        // Encodes slower than the key frames come (1 s after each, every 0.8 s): the S3DFs fall further
        // behind, 1, 2, 3… observations.
        ("realtime", 30, &["--extra-delay-ms", "1000"][..]),
    ] {
        let ns = Namespace::unique(&format!("afsc-{mode}"));
        let out = std::env::temp_dir().join(format!("r3dp-pipeline-{ns}"));
        let names: &[&'static str] = if mode == "inline" {
            &["fast-encoder"]
        } else {
            &["slow-encoder", "fast-encoder"]
        };
        let mut services = Vec::new();
        for &name in names {
            let mut extra = common.to_vec();
            if name == "slow-encoder" {
                extra.extend_from_slice(slow_extra);
            }
            services.push((
                name,
                ChildGuard::spawn(command(name, &ns, mode, tau, &out, &extra)),
            ));
        }
        for (_, s) in &mut services {
            s.wait_for_line("ready", Duration::from_secs(120));
        }
        let mut p = Pipeline {
            services,
            camera: None,
        };
        let tp = Transport::new(&ns, "test-r3df").unwrap();
        let delivery = if mode == "lockstep" {
            Delivery::Lossless { depth: 4 }
        } else {
            Stream::R3df.realtime_delivery()
        };
        let mut sub: Subscriber<TensorHeader> = tp
            .subscriber(
                Stream::R3df,
                ReadMode::Queue,
                PortOptions::default().delivery(delivery),
            )
            .unwrap();
        for _ in 0..3 {
            let _ = sub.try_next().unwrap();
            std::thread::sleep(Duration::from_millis(100));
        }
        let n = frames.to_string();
        let subscribers = names.len().to_string();
        let mut cam_args = common.to_vec();
        cam_args.extend(["--frames", &n, "--wait-subscribers", &subscribers]);
        p.start_camera_with(&ns, mode, tau, &out, &cam_args);
        let got = collect_r3dfs(&mut sub, frames - 1, Duration::from_secs(240));
        let stdout = p.stop();
        let _ = std::fs::remove_dir_all(&out);
        let fast = &stdout["fast-encoder"];
        assert_eq!(
            got.len() as u64 + count_after(fast, "frames dropped"),
            frames,
            "{mode}: every frame's R3DF reached the test or was counted dropped: {fast}"
        );

        // The core, re-run here.
        let (s, _) = settings(&ns, mode, tau, &out, &common);
        let vggt = r3dp_pipeline::models::vggt(&s, None).unwrap();
        let tfpnet = r3dp_pipeline::models::tfpnet(&s, None).unwrap();
        let taps = vggt.config().dpt_taps.to_vec();
        let probe =
            r3dp_transport::pattern::frame_header(0, s.views, s.height, s.width, s.proprio_dim);
        let mut payload = vec![0u8; r3dp_schemas::WireHeader::payload_bytes(&probe).unwrap()];
        let mut images = |id: u64| {
            let h = r3dp_pipeline::camera::synthetic::frame(&s, id, &mut payload);
            r3dp_pipeline::frame::images(&h, &payload).unwrap()
        };
        let zero = candle_core::Tensor::zeros(
            (taps.len(), 1, 1, 1),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap();
        let mut core = Afsc::new(afsc::Config::deploy(tau, s.rebase_max_age), zero);
        let mut key = u64::MAX;
        let (mut late, mut oldest) = (0, 0);
        for (&id, (k, values)) in &got {
            assert_ne!(*k, u64::MAX, "{mode}: frame {id} derives from no S3DF");
            let img = images(id);
            if *k != key {
                let s3df = if *k == id {
                    r3dp_pipeline::models::s3df(&vggt, &img, &taps).unwrap()
                } else {
                    r3dp_pipeline::models::s3df(&vggt, &images(*k), &taps).unwrap()
                };
                core.s3df(*k, s3df);
                key = *k;
            }
            let obs = Obs {
                id,
                episode_start: 0,
            };
            let served = core
                .observe(obs, img, &afsc::Fast::Tfpnet(&tfpnet))
                .unwrap();
            assert_eq!(served.key, Some(*k), "{mode}: frame {id}");
            if mode != "realtime" {
                assert!(
                    served.made == Made::Chained || served.made == Made::OnTime,
                    "{mode}: frame {id}: {:?}",
                    served.made
                );
                assert_eq!(
                    *k,
                    id / tau * tau,
                    "{mode}: frame {id}: the trained chain's key"
                );
            }
            if let Made::Late { s3df } = served.made {
                late += 1;
                oldest = oldest.max(id - s3df);
            }
            let want: Vec<f32> = served.feature.flatten_all().unwrap().to_vec1().unwrap();
            let worst = values
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(
                values.len() == want.len()
                    && values
                        .iter()
                        .zip(&want)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{mode}: frame {id} (key {k}, {:?}): served R3DF differs from the core's by {worst}",
                served.made
            );
        }
        if mode == "realtime" {
            // One observation late, replay and the shortest form agree: only a longer delay tells
            // the served chain from the shortest one.
            assert!(
                oldest >= 2,
                "no S3DF replayed onto from 2 or more observations back ({late} late rebases): {fast}"
            );
        }
        eprintln!(
            "{mode}: {} R3DFs equal the core's, {late} late rebases, the oldest {oldest} observations back",
            got.len()
        );
    }
}

/// #43's must-show through the real processes: the shipped bundle in lockstep through the five
/// services gives the in-process `r3dp eval policy` episodes, episode by episode — success and step
/// count — because every path serves the AFSC core's features and draws the policy's noise from the
/// episode seed and observation index (`noise_seed`, carried on the wire since schema v2). Two
/// seeds nothing was decided on, the default's 4 executed steps and τ = 8; `r3dp eval compare
/// --identical` is the check, so the command a user runs is the one tested.
#[test]
fn lockstep_through_the_services_gives_the_in_process_episodes() {
    let _one = one_pipeline();
    let ns = Namespace::unique("evallive");
    let dir = std::env::temp_dir().join(format!("r3dp-evallive-{ns}"));
    let (inproc, live) = (dir.join("in-process"), dir.join("lockstep"));
    let common = ["--episodes", "2", "--seed-start", "990100", "--tau", "8"];
    // From the repository root, as a user runs them (the shipped policy names its teacher and TFPNet
    // by paths relative to it).
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let run = |args: &[&str]| {
        let out = Command::new(R3DP)
            .current_dir(root)
            .args(args)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        (out.status.code(), text)
    };
    let mut a = vec![
        "eval",
        "policy",
        "--checkpoint",
        BUNDLE,
        "--task",
        "pick-place",
    ];
    a.extend(common);
    a.extend(["--action-steps", "4", "--gif-episodes", "0", "--out"]);
    let inproc_s = inproc.to_str().unwrap();
    a.push(inproc_s);
    let (code, text) = run(&a);
    assert_eq!(code, Some(0), "in process: {text}");
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs/default.toml");
    let ns_s = ns.to_string();
    let live_s = live.to_str().unwrap();
    let mut b = vec!["eval", "policy", "--live", config, "--mode", "lockstep"];
    b.extend(common);
    b.extend(["--namespace", ns_s.as_str(), "--out", live_s]);
    let (code, text) = run(&b);
    assert_eq!(code, Some(0), "lockstep: {text}");
    let eval_info = inproc.join("eval_info.json");
    let episodes = live.join("episodes.json");
    let (code, text) = run(&[
        "eval",
        "compare",
        eval_info.to_str().unwrap(),
        episodes.to_str().unwrap(),
        "--identical",
    ]);
    let _ = std::fs::remove_dir_all(&dir);
    assert_eq!(code, Some(0), "{text}");
    assert!(
        text.contains("2 seeds paired: 2 same outcome (2 identical"),
        "{text}"
    );
}
