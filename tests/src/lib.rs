//! Helpers for the workspace integration tests: child processes that never outlive a test.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

/// The folder with the workspace's binaries (`target/release/`, beside the test's `deps/`), checked
/// to hold `r3dp` (which runs every service as a subcommand): run the tests with
/// `cargo test --release --workspace`, which builds every binary first.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target/<profile>/deps/<test>")
        .to_owned();
    assert!(
        dir.join("r3dp").is_file(),
        "{} missing: run `cargo test --release --workspace` (builds every binary)",
        dir.join("r3dp").display()
    );
    dir
}

/// Serialises the tests that run a whole pipeline: two cores cannot run several side by side without
/// every realtime stage starving, a property of the machine, not of the code under test.
pub fn one_pipeline() -> std::sync::MutexGuard<'static, ()> {
    static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// A child process stopped and reaped when dropped, so a failing test leaves no orphan: SIGTERM first
/// (so it can release its shared memory), SIGKILL after 2 s.
pub struct ChildGuard {
    child: Child,
    stdout: Option<BufReader<ChildStdout>>,
}

impl ChildGuard {
    /// Spawns `cmd` with stdout piped (stderr inherited, so it shows in test output).
    pub fn spawn(mut cmd: Command) -> Self {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("spawning {cmd:?}: {e}"));
        let stdout = child.stdout.take().map(BufReader::new);
        Self { child, stdout }
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Reads stdout lines until one contains `needle`; panics after `timeout` or at EOF.
    pub fn wait_for_line(&mut self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        let out = self.stdout.as_mut().expect("stdout piped");
        let mut line = String::new();
        loop {
            assert!(
                Instant::now() < deadline,
                "no line containing {needle:?} within {timeout:?}"
            );
            line.clear();
            let n = out.read_line(&mut line).expect("reading child stdout");
            assert!(n > 0, "child exited before printing {needle:?}");
            if line.contains(needle) {
                return line.trim_end().to_owned();
            }
        }
    }

    /// Sends `signal` (e.g. `libc::SIGTERM`).
    pub fn signal(&self, signal: i32) {
        // SAFETY: plain kill(2) on our own child's pid.
        let rc = unsafe { libc::kill(self.child.id() as i32, signal) };
        assert_eq!(rc, 0, "kill({}, {signal})", self.child.id());
    }

    /// SIGKILL and reap.
    pub fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// Waits up to `timeout` for the child to exit; `None` if it is still running.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                return Some(s);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Remaining stdout after exit.
    pub fn rest_of_stdout(&mut self) -> String {
        use std::io::Read;
        let mut s = String::new();
        if let Some(o) = self.stdout.as_mut() {
            let _ = o.read_to_string(&mut s);
        }
        s
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            r3dp_transport::shutdown::terminate(&mut self.child, Duration::from_secs(2));
        }
    }
}
