//! The config file as written: serde types with the defaults of every node key. The `[pipeline]`
//! table is `r3dp_settings::Pipeline` itself; only the supervisor's own keys live here.

use serde::Deserialize;
use std::collections::BTreeMap;
use toml::Spanned;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawConfig {
    #[serde(default)]
    pub pipeline: r3dp_settings::Pipeline,
    #[serde(default)]
    pub nodes: Vec<RawNode>,
}

/// What a node does when it stops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    OnFailure,
    Always,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct RawNode {
    pub id: Spanned<String>,
    pub path: Spanned<String>,
    #[serde(default)]
    pub args: Vec<String>,
    #[serde(default)]
    pub env: BTreeMap<String, String>,
    #[serde(default)]
    pub inputs: Vec<String>,
    #[serde(default)]
    pub cpu_affinity: Option<Vec<usize>>,
    #[serde(default = "default_policy")]
    pub restart_policy: RestartPolicy,
    #[serde(default = "default_max_restarts")]
    pub max_restarts: u32,
    #[serde(default = "default_restart_delay")]
    pub restart_delay: f64,
    #[serde(default = "default_max_restart_delay")]
    pub max_restart_delay: f64,
    #[serde(default = "default_restart_window")]
    pub restart_window: f64,
    #[serde(default = "default_health")]
    pub health_check_timeout: f64,
    #[serde(default = "default_required")]
    pub required: bool,
    #[serde(default)]
    pub realtime: bool,
    #[serde(default = "default_realtime_priority")]
    pub realtime_priority: i64,
}

fn default_policy() -> RestartPolicy {
    RestartPolicy::OnFailure
}
fn default_max_restarts() -> u32 {
    5
}
fn default_restart_delay() -> f64 {
    0.5
}
fn default_max_restart_delay() -> f64 {
    8.0
}
fn default_restart_window() -> f64 {
    60.0
}
fn default_realtime_priority() -> i64 {
    50
}
fn default_required() -> bool {
    true
}
fn default_health() -> f64 {
    5.0
}
