//! Resource faults, each created for real in a private mount namespace (`unshare`): a `/dev/shm` too
//! small for the pipeline's segments, a disk that fills up during `r3dp record`, a runtime folder
//! that cannot be written. Each must end in a clear error and a non-zero exit — never a bus error,
//! never a half-written file.

use r3dp_schemas::Namespace;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};
use std::process::Output;

fn r3dp() -> PathBuf {
    r3dp_tests::bin_dir().join("r3dp")
}

/// Runs `script` with `sh -c` in a private mount namespace: `unshare -m` as root, `unshare -rm` (a
/// user namespace too) otherwise. Fails, never skips, where the machine allows neither: the script
/// must print `MOUNTED` once its mounts are in place.
fn in_mount_namespace(script: &str, env: &[(&str, &Path)]) -> Output {
    let root = std::fs::metadata("/proc/self").is_ok_and(|m| m.uid() == 0);
    let flags = if root { "-m" } else { "-rm" };
    let mut cmd = std::process::Command::new("unshare");
    cmd.args([flags, "sh", "-c", script]);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let out = cmd.output().expect("running unshare (util-linux)");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("MOUNTED"),
        "these tests need a private mount namespace (`unshare {flags}`) to mount a small tmpfs; \
         it failed here:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn text(out: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A camera-only pipeline config (synthetic frames, realtime) in `dir`.
fn camera_config(dir: &Path, ns: &Namespace) -> PathBuf {
    let path = dir.join("camera.toml");
    std::fs::write(
        &path,
        format!(
            "[pipeline]\nnamespace = \"{ns}\"\nmode = \"realtime\"\nout = \"{}\"\n\
             [pipeline.camera]\nsource = \"synthetic\"\n",
            dir.join("out").display()
        ),
    )
    .unwrap();
    path
}

#[test]
fn a_dev_shm_too_small_for_a_stream_is_a_clear_error_at_start_up_not_a_bus_error() {
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("shm");
    let config = camera_config(dir.path(), &ns);
    let runtime = dir.path().join("runtime");
    let camera = |size: &str| {
        in_mount_namespace(
            &format!(
                "mount -t tmpfs -o size={size} tmpfs /dev/shm && echo MOUNTED && exec {} camera \
                 --config {} --frames 3 --wait-subscribers 0",
                r3dp().display(),
                config.display()
            ),
            &[("R3DP_RUNTIME_DIR", &runtime)],
        )
    };
    // 256 KiB: room for the small segments, not for the frames' (2 views of 224×126 RGB, a few
    // chunks deep). Without the reservation this camera died of SIGBUS after `ready`.
    let small = camera("256k");
    let (stdout, stderr) = text(&small);
    assert_eq!(
        small.status.code(),
        Some(1),
        "exit status {:?}\nstdout: {stdout}\nstderr: {stderr}",
        small.status
    );
    assert!(
        !stdout.contains("ready"),
        "it must fail before ready: {stdout}"
    );
    for needle in [
        "/dev/shm is too small",
        &format!("r3dp/{ns}/frames"),
        "MiB are free",
        "--shm-size",
    ] {
        assert!(stderr.contains(needle), "{needle:?} missing from: {stderr}");
    }
    // The same camera with room enough runs: the error above is about the room, nothing else.
    let big = camera("64m");
    let (stdout, stderr) = text(&big);
    assert!(big.status.success(), "stdout: {stdout}\nstderr: {stderr}");
    assert!(stdout.contains("sent 3 frames"), "{stdout}");
}

#[test]
fn a_disk_filling_up_during_record_is_a_clear_error_that_leaves_no_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let (mnt, saved) = (dir.path().join("small"), dir.path().join("saved"));
    std::fs::create_dir_all(&mnt).unwrap();
    std::fs::create_dir_all(&saved).unwrap();
    // A pick-place episode is ~100 KB: 250 KiB holds two, the third fills the disk. The listing
    // and the copies happen inside the namespace (the tmpfs goes with it).
    let out = in_mount_namespace(
        &format!(
            "mount -t tmpfs -o size=250k tmpfs {m} && echo MOUNTED && echo keep > {m}/keep.txt && \
             {r3dp} record --task pick-place --episodes 4 --seed 0 --out {m}/eps --no-progress; echo rc=$?; \
             echo LISTING; ls -a {m}/eps; echo END; cat {m}/keep.txt; cp {m}/eps/*.mcap {s}/",
            m = mnt.display(),
            s = saved.display(),
            r3dp = r3dp().display()
        ),
        &[],
    );
    let (stdout, stderr) = text(&out);
    assert!(
        stdout.contains("rc=1\n"),
        "record must exit 1: {stdout}\n{stderr}"
    );
    assert!(
        stderr.contains("No space left on device")
            && stderr.contains(&format!("{}/eps/", mnt.display())),
        "the error must name the file and the cause: {stderr}"
    );
    let listing: Vec<&str> = stdout
        .split("LISTING\n")
        .nth(1)
        .and_then(|s| s.split("END\n").next())
        .unwrap()
        .lines()
        .filter(|l| *l != "." && *l != "..")
        .collect();
    assert!(
        listing.iter().all(|f| f.ends_with(".mcap")),
        "only complete episodes may remain, no partial file: {listing:?}"
    );
    assert!(
        !listing.is_empty() && listing.len() < 4,
        "some, not all, episodes fit: {listing:?}"
    );
    assert!(
        stdout.contains("END\nkeep\n"),
        "the other file is intact: {stdout}"
    );
    // What was left is whole: every episode reads back and checks.
    for f in &listing {
        r3dp_sim::episode::Episode::read(&saved.join(f))
            .unwrap_or_else(|e| panic!("{f} left behind unreadable: {e}"));
    }
}

#[test]
fn a_runtime_folder_that_cannot_be_written_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("rofs");
    let config = camera_config(dir.path(), &ns);
    let ro = dir.path().join("ro");
    std::fs::create_dir_all(&ro).unwrap();
    // A read-only bind mount: even root cannot write there (mode bits do not stop root).
    let out = in_mount_namespace(
        &format!(
            "mount --bind {ro} {ro} && mount -o remount,bind,ro {ro} && echo MOUNTED && exec {} \
             camera --config {} --frames 3 --wait-subscribers 0",
            r3dp().display(),
            config.display(),
            ro = ro.display()
        ),
        &[("R3DP_RUNTIME_DIR", &ro.join("runtime"))],
    );
    let (stdout, stderr) = text(&out);
    assert_eq!(out.status.code(), Some(1), "{stdout}\n{stderr}");
    for needle in [
        "cannot create the runtime folder",
        "Read-only file system",
        "set R3DP_RUNTIME_DIR to a writable folder",
    ] {
        assert!(stderr.contains(needle), "{needle:?} missing from: {stderr}");
    }
}

/// `realtime = true` (the supervisor passes the priority in `R3DP_REALTIME_PRIORITY`): the service
/// runs SCHED_FIFO with its memory locked where the OS allows it (root here), and otherwise says
/// why and runs on; a priority out of range is an error.
#[test]
fn a_realtime_service_runs_sched_fifo_or_says_why_not() {
    let dir = tempfile::tempdir().unwrap();
    let ns = Namespace::unique("rt");
    let config = camera_config(dir.path(), &ns);
    let camera = |prio: &str| {
        std::process::Command::new(r3dp())
            .args(["camera", "--config"])
            .arg(&config)
            .args(["--frames", "3", "--wait-subscribers", "0"])
            .env(r3dp_schemas::REALTIME_ENV, prio)
            .env("RUST_LOG", "info")
            .env("R3DP_RUNTIME_DIR", dir.path().join("runtime"))
            .output()
            .unwrap()
    };
    let out = camera("10");
    let (stdout, stderr) = text(&out);
    assert!(out.status.success(), "{stdout}\n{stderr}");
    // Where this machine lets a process run SCHED_FIFO and lock its memory (root with
    // CAP_SYS_NICE and CAP_IPC_LOCK, real-time budget above 0), the service must get both.
    let ipc_lock = r3dp_pipeline::has_capability(14);
    let fifo_ok = std::process::Command::new("chrt")
        .args(["-f", "10", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if fifo_ok && ipc_lock {
        assert!(
            stderr.contains("realtime: SCHED_FIFO, memory locked"),
            "this machine allows SCHED_FIFO and mlockall: {stderr}"
        );
    } else {
        assert!(
            stderr.contains("realtime: SCHED_FIFO, memory locked")
                || stderr.contains("the OS refused part of it"),
            "{stderr}"
        );
    }
    let bad = camera("120");
    let (stdout, stderr) = text(&bad);
    assert_eq!(bad.status.code(), Some(1), "{stdout}\n{stderr}");
    assert!(
        stderr.contains("expected a SCHED_FIFO priority, 1 to 99"),
        "{stderr}"
    );
}
