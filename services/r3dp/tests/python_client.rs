//! The Python client (`shared/python/`) against this build: its layout test (the `ctypes` mirrors
//! against `schemas/wire.json`), its stale-step rule, and a real `r3dp up` with
//! `source = "external"` fed 200 frames by Python, one action chunk back per frame.
//!
//! The interpreter is `$R3DP_PYTHON`, else `target/pyenv/bin/python`, which
//! `shared/python/setup-venv.sh` creates from PyPI (iceoryx2 0.10.0, numpy) when it is missing.

use std::path::{Path, PathBuf};
use std::process::Command;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn python(root: &Path) -> PathBuf {
    if let Some(p) = std::env::var_os("R3DP_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = root.join("target/pyenv");
    let python = venv.join("bin/python");
    if !python.exists() {
        let out = Command::new(root.join("shared/python/setup-venv.sh"))
            .arg(&venv)
            .output()
            .expect("run shared/python/setup-venv.sh");
        assert!(
            out.status.success(),
            "shared/python/setup-venv.sh failed (it installs iceoryx2 0.10.0 and numpy from \
             PyPI; or set R3DP_PYTHON to an interpreter that has them):\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    python
}

#[test]
fn python_client_tests_pass_against_this_build() {
    let root = workspace();
    let py = python(&root);
    let out = Command::new(&py)
        .args(["-m", "unittest", "discover", "-v", "-s"])
        .arg(root.join("shared/python/tests"))
        .env("PYTHONPATH", root.join("shared/python"))
        .env("R3DP_BIN", env!("CARGO_BIN_EXE_r3dp"))
        .current_dir(&root)
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", py.display()));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        out.status.success(),
        "the Python client's tests failed:\n{text}"
    );
    // unittest prints "Ran N tests": all of them ran (10 today), none was skipped.
    let ran: usize = text
        .lines()
        .find_map(|l| {
            l.strip_prefix("Ran ")?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no \"Ran N tests\" line:\n{text}"));
    assert!(ran >= 10, "only {ran} Python tests ran:\n{text}");
    assert!(text.contains("OK") && !text.contains("skipped"), "{text}");
}
