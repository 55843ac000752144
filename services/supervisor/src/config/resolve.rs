//! Where a node's program is: a built-in service runs as `r3dp <service>`; any other `path` is a
//! program looked up next to `r3dp`, then on `$PATH`, or relative to the config's folder.

use std::path::{Path, PathBuf};

/// Where programs are looked up.
#[derive(Debug, Clone)]
pub struct Resolver {
    /// Folders searched for bare names (the `r3dp` executable's own folder first).
    pub dirs: Vec<PathBuf>,
    /// Relative paths (with a `/`) and the config's own paths are relative to this folder.
    pub base: PathBuf,
}

/// The multi-call binary that runs the built-in services.
pub const R3DP: &str = "r3dp";

impl Resolver {
    /// Next to the running executable, then `$PATH`.
    pub fn standard(config_dir: &Path) -> Self {
        let mut dirs = Vec::new();
        if let Some(d) = std::env::current_exe()
            .ok()
            .and_then(|p| p.parent().map(Path::to_owned))
        {
            dirs.push(d);
        }
        if let Some(path) = std::env::var_os("PATH") {
            dirs.extend(std::env::split_paths(&path));
        }
        Self {
            dirs,
            base: config_dir.to_owned(),
        }
    }

    /// The program `name` names.
    pub(super) fn resolve(&self, name: &str) -> Result<PathBuf, String> {
        if name.contains('/') {
            let p = self.base.join(name);
            return if p.is_file() {
                Ok(p)
            } else {
                Err(format!("program {} does not exist", p.display()))
            };
        }
        self.dirs
            .iter()
            .map(|d| d.join(name))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                format!(
                    "program {name:?} not found next to the r3dp executable or on PATH (build it \
                     with `cargo build --release -p r3dp`)"
                )
            })
    }

    /// The `r3dp` binary, which runs the built-in services.
    pub(super) fn r3dp(&self) -> Result<PathBuf, String> {
        self.resolve(R3DP)
            .map_err(|e| format!("built-in services run as `r3dp <service>`, but the {e}"))
    }
}
