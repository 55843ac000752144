//! How a service is started: the resolved config file and its node id.

use crate::bundle::Bundle;
use anyhow::{Context, Result};
use r3dp_schemas::Stage;
use r3dp_settings::Pipeline;
use r3dp_transport::WaitStrategy;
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
    /// Fault injection (supervisor tests): fail at every start, before `ready`.
    #[arg(long, hide = true)]
    pub fault_fail_start: bool,
    /// How the service waits for its main input: `event` (sleep until the publisher's wake-up),
    /// `busy-poll` (spin: µs latency, a core at 100 %), or `predict[:MICROSECONDS]` (sleep until
    /// that long before the next sample is due, then spin; default 200 µs). `r3dp-perf transport`
    /// measures each with its CPU cost.
    #[arg(long, default_value = "event", value_parser = parse_wait)]
    pub wait: WaitStrategy,
}

/// `event` | `busy-poll` | `predict[:MICROSECONDS]`.
fn parse_wait(s: &str) -> std::result::Result<WaitStrategy, String> {
    match s.split_once(':') {
        None if s == "event" => Ok(WaitStrategy::Event),
        None if s == "busy-poll" => Ok(WaitStrategy::BusyPoll),
        None if s == "predict" => Ok(WaitStrategy::Predict {
            margin: std::time::Duration::from_micros(200),
        }),
        Some(("predict", us)) => match us.parse::<u64>() {
            Ok(us) if (1..=1_000_000).contains(&us) => Ok(WaitStrategy::Predict {
                margin: std::time::Duration::from_micros(us),
            }),
            _ => Err(format!(
                "{us:?}: expected predict:MICROSECONDS, 1 to 1000000"
            )),
        },
        _ => Err(format!(
            "{s:?}: expected event, busy-poll or predict[:MICROSECONDS]"
        )),
    }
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
    /// How it waits for its main input (`--wait`).
    pub wait: WaitStrategy,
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

/// `realtime = true` on the node ([`r3dp_schemas::REALTIME_ENV`] holds the priority): locks the
/// process's memory (no page faults on the hot path) and runs it SCHED_FIFO, as dora's `--rt`
/// does. Where the OS refuses — no CAP_SYS_NICE or RLIMIT_RTPRIO, a small RLIMIT_MEMLOCK — a warning
/// says so and the service runs as before: a refused real-time request must not stop a pipeline.
fn apply_realtime() -> Result<()> {
    let name = r3dp_schemas::REALTIME_ENV;
    let prio: i32 = match std::env::var(name) {
        Ok(v) => match v.trim().parse() {
            Ok(p) if (1..=99).contains(&p) => p,
            _ => anyhow::bail!("{name}={v:?}: expected a SCHED_FIFO priority, 1 to 99"),
        },
        Err(std::env::VarError::NotPresent) => return Ok(()),
        Err(e) => anyhow::bail!("{name}: {e}"),
    };
    // MCL_FUTURE under a finite RLIMIT_MEMLOCK without CAP_IPC_LOCK would make every later
    // allocation past the limit fail (and abort the service): lock only where nothing can run out.
    let unlimited = {
        // SAFETY: getrlimit fills the zeroed struct we own.
        let mut r: libc::rlimit = unsafe { std::mem::zeroed() };
        (unsafe { libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut r) } == 0
            && r.rlim_cur == libc::RLIM_INFINITY)
            || has_capability(14) // CAP_IPC_LOCK
    };
    // SAFETY: plain syscalls on this process with valid arguments.
    let (locked, fifo) = unsafe {
        let locked = unlimited && libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0;
        let lock_err = if unlimited {
            std::io::Error::last_os_error()
        } else {
            std::io::Error::other("RLIMIT_MEMLOCK is finite and CAP_IPC_LOCK missing: not locked")
        };
        let param = libc::sched_param {
            sched_priority: prio,
        };
        let fifo = libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0;
        let fifo_err = std::io::Error::last_os_error();
        (
            locked.then_some(()).ok_or(lock_err),
            fifo.then_some(()).ok_or(fifo_err),
        )
    };
    match (&locked, &fifo) {
        (Ok(()), Ok(())) => tracing::info!(priority = prio, "realtime: SCHED_FIFO, memory locked"),
        _ => tracing::warn!(
            priority = prio,
            mlockall = %locked.as_ref().err().map_or("ok".into(), |e| e.to_string()),
            sched_fifo = %fifo.as_ref().err().map_or("ok".into(), |e| e.to_string()),
            "realtime = true but the OS refused part of it (needs CAP_SYS_NICE / RLIMIT_RTPRIO and \
             RLIMIT_MEMLOCK, e.g. root or `ulimit -r 99 -l unlimited`); running without it"
        ),
    }
    Ok(())
}

/// Whether this process has capability `bit` in its effective set (`/proc/self/status`), e.g.
/// 14 = `CAP_IPC_LOCK`. Also what the realtime test asks of the machine it runs on.
pub fn has_capability(bit: u32) -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            let hex = s
                .lines()
                .find_map(|l| l.strip_prefix("CapEff:"))?
                .trim()
                .to_owned();
            u64::from_str_radix(&hex, 16).ok()
        })
        .is_some_and(|caps| caps & (1 << bit) != 0)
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
        apply_realtime()?;
        anyhow::ensure!(
            !self.fault_fail_start,
            "{}: fault injection: failing at start-up (--fault-fail-start)",
            stage.service_name()
        );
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
            wait: self.wait,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wait_strategies_parse_and_a_bad_one_is_named() {
        assert_eq!(parse_wait("event"), Ok(WaitStrategy::Event));
        assert_eq!(parse_wait("busy-poll"), Ok(WaitStrategy::BusyPoll));
        let us = |n| WaitStrategy::Predict {
            margin: std::time::Duration::from_micros(n),
        };
        assert_eq!(parse_wait("predict"), Ok(us(200)));
        assert_eq!(parse_wait("predict:50"), Ok(us(50)));
        assert!(
            parse_wait("predict:0")
                .unwrap_err()
                .contains("1 to 1000000")
        );
        assert!(
            parse_wait("spin")
                .unwrap_err()
                .contains("expected event, busy-poll")
        );
    }
}
