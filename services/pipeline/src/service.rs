//! How a service is started: the resolved config file and its node id.

use crate::bundle::Bundle;
use anyhow::{Context, Result};
use r3dp_schemas::Stage;
use r3dp_settings::Pipeline;
use std::path::PathBuf;

/// The arguments every service takes: which config, which node. Everything else a service needs is
/// in the config's `[pipeline]` table; service-specific options (`--frames`, `--schedule`) are the
/// node's own `args`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServiceArgs {
    /// The pipeline config (the supervisor passes the resolved one it wrote; any config with a
    /// `[pipeline]` table works).
    #[arg(long)]
    pub config: PathBuf,
    /// Node id: names the output folder `<out>/<node>/` (default: the service's name).
    #[arg(long)]
    pub node: Option<String>,
    /// Fault injection (supervisor tests): exit with status 3 after producing this many outputs.
    #[arg(long, hide = true)]
    pub fault_crash_after: Option<u64>,
    /// Fault injection (supervisor tests): stop working and heartbeating after this many outputs.
    #[arg(long, hide = true)]
    pub fault_hang_after: Option<u64>,
}

/// A service's loaded and checked settings.
#[derive(Debug, Clone)]
pub struct Service {
    pub stage: Stage,
    pub settings: Pipeline,
    /// The trained policy bundle, checked against the settings.
    pub bundle: Option<Bundle>,
    /// The node's output folder.
    pub out: PathBuf,
    /// How many times the supervisor started this node before ([`r3dp_schemas::GENERATION_ENV`];
    /// 0 without a supervisor). The camera numbers its frames from it.
    pub generation: u32,
    pub fault_crash_after: Option<u64>,
    pub fault_hang_after: Option<u64>,
}

/// The start count the supervisor set ([`r3dp_schemas::GENERATION_ENV`]); 0 when unset.
fn generation() -> Result<u32> {
    let name = r3dp_schemas::GENERATION_ENV;
    match std::env::var(name) {
        Ok(v) => v.trim().parse().map_err(|_| {
            anyhow::anyhow!("{name}={v:?}: expected how many times the supervisor started this node before (0 or more)")
        }),
        Err(std::env::VarError::NotPresent) => Ok(0),
        Err(e) => anyhow::bail!("{name}: {e}"),
    }
}

impl ServiceArgs {
    /// Loads and checks the config for `stage`.
    pub fn load(&self, stage: Stage) -> Result<Service> {
        let settings = Pipeline::load(&self.config)
            .map_err(anyhow::Error::msg)
            .with_context(|| format!("{}: loading its config", stage.service_name()))?;
        // The same check and message as `r3dp check` (file:line: key: message).
        let bundle = crate::bundle::check(&settings).map_err(|e| {
            let text = std::fs::read_to_string(&self.config).unwrap_or_default();
            anyhow::anyhow!(
                "{}:{}: {e}",
                self.config.display(),
                r3dp_settings::line_of(&text, &e.key).unwrap_or(0)
            )
        })?;
        let node = self
            .node
            .clone()
            .unwrap_or_else(|| stage.service_name().to_owned());
        anyhow::ensure!(
            !node.is_empty() && !node.contains('/'),
            "--node {node:?}: expected a non-empty id without `/`"
        );
        Ok(Service {
            stage,
            out: settings.node_out(&node),
            settings,
            bundle,
            generation: generation()?,
            fault_crash_after: self.fault_crash_after,
            fault_hang_after: self.fault_hang_after,
        })
    }
}
