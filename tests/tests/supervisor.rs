//! `r3dp up CONFIG`: restarts with back-off, giving up past `max_restarts`, hung services, SIGTERM
//! shutdown without orphans or leftovers, and `r3dp check` on bad configs. Real processes.
//!
//! The service binaries are looked up next to the `r3dp` binary (`target/release/`): run these tests
//! with `cargo test --release --workspace`, which builds every binary first.

use r3dp_schemas::Namespace;
use r3dp_tests::ChildGuard;
use r3dp_transport::Transport;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

/// A config: realtime simulator pipeline, τ = 2, with extra lines per node id.
fn config(ns: &Namespace, out: &Path, duration: f64, extra: &[(&str, &str)]) -> String {
    let node = |id: &str, inputs: &str| {
        let more: String = extra
            .iter()
            .filter(|(n, _)| *n == id)
            .map(|(_, l)| format!("{l}\n"))
            .collect();
        format!(
            "[[nodes]]\nid = \"{id}\"\npath = \"{id}\"\ninputs = [{inputs}]\nenv = {{ RAYON_NUM_THREADS = \"1\" }}\n{more}\n"
        )
    };
    format!(
        "[pipeline]\nnamespace = \"{ns}\"\ntau = 2\nduration = {duration}\nout = \"{}\"\n\
         [pipeline.camera]\nsource = \"sim\"\n\n{}{}{}{}{}",
        out.display(),
        node("policy", "\"fuser/fused\""),
        node("fuser", "\"camera/frames\", \"fast-encoder/r3df\""),
        node("fast-encoder", "\"camera/frames\", \"slow-encoder/s3df\""),
        node("slow-encoder", "\"camera/frames\""),
        node("camera", "\"policy/actions\""),
    )
}

struct Run {
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

fn up(text: &str, dir: &Path) -> Run {
    let file = dir.join("pipeline.toml");
    std::fs::write(&file, text).unwrap();
    let out = Command::new(r3dp_tests::bin_dir().join("r3dp"))
        .arg("up")
        .arg(&file)
        .output()
        .unwrap();
    Run {
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

impl Run {
    /// Asserts the exit code, showing both output streams when it differs.
    fn expect_code(&self, code: i32) {
        assert_eq!(
            self.code,
            Some(code),
            "stdout:\n{}\nstderr:\n{}",
            self.stdout,
            self.stderr
        );
    }
}

/// The row of `id` in the end-of-run service table: restarts, produced.
fn row(stdout: &str, id: &str) -> (u64, u64) {
    let line = stdout
        .lines()
        .find(|l| l.split_whitespace().next() == Some(id))
        .unwrap_or_else(|| panic!("no row for {id} in:\n{stdout}"));
    let f: Vec<&str> = line.split_whitespace().collect();
    (f[1].parse().unwrap(), f[2].parse().unwrap_or(0))
}

#[test]
fn a_crashing_service_is_restarted_with_backoff_and_the_pipeline_carries_on() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("sup-crash");
    let text = config(
        &ns,
        &dir.path().join("out"),
        9.0,
        &[
            ("slow-encoder", "args = [\"--fault-crash-after\", \"2\"]"),
            ("slow-encoder", "restart_delay = 0.2\nmax_restarts = 20"),
        ],
    );
    let r = up(&text, dir.path());
    r.expect_code(0);
    let (restarts, _) = row(&r.stdout, "slow-encoder");
    assert!(
        restarts >= 2,
        "slow encoder restarted {restarts} times:\n{}",
        r.stdout
    );
    // Doubling back-off: 0.2 s, then 0.4 s.
    assert!(
        r.stderr.contains("delay_s=0.2") && r.stderr.contains("delay_s=0.4"),
        "{}",
        r.stderr
    );
    // The fast path kept producing meanwhile (~80 frames at 10 Hz in 9 s; a loaded 2-core machine
    // gets 45–60 chunks through, so the bound only rules out a stalled fast path).
    let (_, chunks) = row(&r.stdout, "policy");
    assert!(
        chunks >= 20,
        "policy produced {chunks} chunks:\n{}",
        r.stdout
    );
    assert!(
        Transport::leftovers(&ns).is_empty(),
        "{:?}",
        Transport::leftovers(&ns)
    );
}

#[test]
fn past_max_restarts_the_supervisor_stops_everything_and_says_why() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("sup-give-up");
    let text = config(
        &ns,
        &dir.path().join("out"),
        60.0,
        &[
            ("fuser", "args = [\"--fault-crash-after\", \"3\"]"),
            ("fuser", "restart_delay = 0.1\nmax_restarts = 2"),
        ],
    );
    let t0 = Instant::now();
    let r = up(&text, dir.path());
    r.expect_code(1);
    assert!(
        t0.elapsed() < Duration::from_secs(50),
        "gave up long before the 60 s duration"
    );
    assert!(
        r.stderr.contains("fuser failed 3 times") && r.stderr.contains("max_restarts = 2"),
        "{}",
        r.stderr
    );
    assert_eq!(row(&r.stdout, "fuser").0, 2);
}

/// A slow encoder that fails at every start, marked `required = false` (as the default config
/// marks it): restarted with back-off up to `max_restarts`, then given up with the reason printed,
/// while the fast path runs on without key frames and the run ends normally (#19).
#[test]
fn a_slow_encoder_failing_at_every_start_is_given_up_and_the_fast_path_runs_on() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("sup-optional");
    let text = config(
        &ns,
        &dir.path().join("out"),
        14.0,
        &[
            ("slow-encoder", "args = [\"--fault-fail-start\"]"),
            (
                "slow-encoder",
                "restart_delay = 0.1\nmax_restarts = 2\nrequired = false",
            ),
        ],
    );
    let r = up(&text, dir.path());
    r.expect_code(0);
    for needle in [
        "slow-encoder: given up, the pipeline goes on without it (required = false): slow-encoder \
         failed 3 times within restart_window",
        "fault injection: failing at start-up",
        "slow-encoder: given up, the run went on without it",
    ] {
        assert!(
            r.stdout.contains(needle),
            "{needle:?} missing:\n{}",
            r.stdout
        );
    }
    // Back-off between the starts: 0.1 s, then 0.2 s.
    assert!(
        r.stderr.contains("delay_s=0.1") && r.stderr.contains("delay_s=0.2"),
        "{}",
        r.stderr
    );
    assert_eq!(row(&r.stdout, "slow-encoder").0, 2);
    // The fast path ran on: the fast encoder waits 5 s for an episode's first S3DF, then goes on
    // (~90 frames at 10 Hz in the 9 s left; the bound only rules out a stalled fast path).
    let (_, chunks) = row(&r.stdout, "policy");
    assert!(
        chunks >= 10,
        "policy produced {chunks} chunks:\n{}",
        r.stdout
    );
    assert!(
        Transport::leftovers(&ns).is_empty(),
        "{:?}",
        Transport::leftovers(&ns)
    );
}

/// A crashed camera comes back numbering its frames after its last start's (the supervisor passes
/// the start count, `R3DP_GENERATION`), so the fast encoder sees each restart as new frames — and
/// rebases on them — instead of old ids (#19).
#[test]
fn a_restarted_camera_continues_its_frame_ids_past_the_last_start() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("sup-camera");
    let out = dir.path().join("out");
    let text = config(
        &ns,
        &out,
        9.0,
        &[
            ("camera", "args = [\"--fault-crash-after\", \"20\"]"),
            ("camera", "restart_delay = 0.2\nmax_restarts = 20"),
        ],
    );
    let r = up(&text, dir.path());
    r.expect_code(0);
    let (restarts, _) = row(&r.stdout, "camera");
    assert!(restarts >= 1, "camera never restarted:\n{}", r.stdout);
    let log = std::fs::read_to_string(out.join("fast-encoder").join("fast-encoder.log")).unwrap();
    let line = log
        .lines()
        .find(|l| l.contains("camera restarts"))
        .unwrap_or_else(|| panic!("no end-of-run line in the fast encoder's log:\n{log}"));
    let seen: u64 = line
        .split("camera restarts")
        .next()
        .and_then(|h| h.split_whitespace().last())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count in {line:?}"));
    // The last restart may come too late for its frames to reach the fast encoder.
    assert!(
        (1..=restarts).contains(&seen),
        "{restarts} camera restarts, the fast encoder saw {seen}: {line}"
    );
}

#[test]
fn a_hung_service_is_killed_and_restarted_after_health_check_timeout() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("sup-hang");
    let text = config(
        &ns,
        &dir.path().join("out"),
        9.0,
        &[
            ("fast-encoder", "args = [\"--fault-hang-after\", \"15\"]"),
            (
                "fast-encoder",
                "health_check_timeout = 1.5\nrestart_delay = 0.2",
            ),
        ],
    );
    let r = up(&text, dir.path());
    r.expect_code(0);
    assert!(r.stderr.contains("hung"), "{}", r.stderr);
    let (restarts, _) = row(&r.stdout, "fast-encoder");
    assert!(restarts >= 1, "{}", r.stdout);
}

#[test]
fn sigterm_stops_every_child_within_two_seconds_and_leaves_nothing_behind() {
    let _one = r3dp_tests::one_pipeline();
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("sup-term");
    let out = dir.path().join("out");
    let file = dir.path().join("pipeline.toml");
    std::fs::write(&file, config(&ns, &out, 0.0, &[])).unwrap();
    let mut cmd = Command::new(r3dp_tests::bin_dir().join("r3dp"));
    cmd.arg("up").arg(&file);
    let mut sup = ChildGuard::spawn(cmd);
    sup.wait_for_line("all 5 services ready", Duration::from_secs(120));
    std::thread::sleep(Duration::from_secs(2));
    // The children's pids, from their heartbeats.
    let pids: Vec<i32> = ["camera", "slow-encoder", "fast-encoder", "fuser", "policy"]
        .iter()
        .map(|id| {
            r3dp_telemetry::Heartbeat::read_dir(&out.join(id).join("health"))
                .unwrap_or_else(|| panic!("{id} wrote no heartbeat"))
                .pid as i32
        })
        .collect();
    let t0 = Instant::now();
    sup.signal(libc::SIGTERM);
    let status = sup
        .wait_timeout(Duration::from_secs(4))
        .expect("supervisor still running 4 s after SIGTERM");
    assert!(status.success(), "{status:?}");
    assert!(
        t0.elapsed() < Duration::from_millis(2500),
        "took {:?}",
        t0.elapsed()
    );
    for pid in pids {
        // SAFETY: signal 0 only probes whether the pid exists.
        let alive = unsafe { libc::kill(pid, 0) } == 0;
        assert!(!alive, "child {pid} outlived the supervisor");
    }
    assert!(
        Transport::leftovers(&ns).is_empty(),
        "{:?}",
        Transport::leftovers(&ns)
    );
    let report = sup.rest_of_stdout();
    assert!(
        report.contains("p99") && report.contains("fast_encoder.end_to_end"),
        "{report}"
    );
}

#[test]
fn check_reports_file_line_and_key_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("sup-check");
    let good = config(&ns, &dir.path().join("out"), 1.0, &[]);
    let file = dir.path().join("good.toml");
    std::fs::write(&file, &good).unwrap();
    let r = Command::new(r3dp_tests::bin_dir().join("r3dp"))
        .arg("check")
        .arg(&file)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(
        String::from_utf8_lossy(&r.stdout)
            .contains("policy → fuser → fast-encoder → slow-encoder → camera")
    );

    let bad = good.replace("tau = 2", "tau = 0");
    let file = dir.path().join("bad.toml");
    std::fs::write(&file, &bad).unwrap();
    let r = Command::new(r3dp_tests::bin_dir().join("r3dp"))
        .arg("check")
        .arg(&file)
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(2));
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(
        e.contains("bad.toml:3: pipeline.tau: τ must be at least 1"),
        "{e}"
    );
    // `up` refuses it the same way, starting nothing.
    let r = Command::new(r3dp_tests::bin_dir().join("r3dp"))
        .arg("up")
        .arg(&file)
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(2));
}

/// The shipped configs pass `r3dp check` where they lie (their relative bundle paths resolve
/// against the file), and an external source's silence timeout out of range is refused naming it.
#[test]
fn the_shipped_configs_check_and_an_external_timeout_out_of_range_is_refused() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let check = |file: &Path| {
        Command::new(r3dp_tests::bin_dir().join("r3dp"))
            .arg("check")
            .arg(file)
            .output()
            .unwrap()
    };
    for name in ["default.toml", "external.toml"] {
        let r = check(&root.join("configs").join(name));
        assert!(
            r.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
    let text = std::fs::read_to_string(root.join("configs/external.toml")).unwrap();
    assert!(text.contains("source = \"external\""), "{text}");
    let checkpoints = std::fs::canonicalize(root.join("checkpoints")).unwrap();
    let bad = text
        .replace(
            "bundle = \"../checkpoints",
            &format!("bundle = \"{}", checkpoints.display()),
        )
        .replace("external_timeout = 5.0", "external_timeout = 0.01");
    assert!(bad.contains("external_timeout = 0.01"), "{bad}");
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("external.toml");
    std::fs::write(&file, bad).unwrap();
    let r = check(&file);
    assert_eq!(r.status.code(), Some(2), "{r:?}");
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(
        e.contains("pipeline.camera.external_timeout: 0.01: expected 0.1 to 3600 seconds"),
        "{e}"
    );
}
