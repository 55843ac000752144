//! Pipeline configs: TOML in dora-rs's vocabulary (`nodes`, `id`, `path`, `args`, `env`, `inputs`,
//! `cpu_affinity`, `restart_policy`, `max_restarts`, `restart_delay`, `max_restart_delay`,
//! `restart_window`, `health_check_timeout`) plus one `[pipeline]` table with the settings every
//! service shares. Every problem is reported with file, line and key.

use serde::Deserialize;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Duration;
use toml::Spanned;

/// A config problem, located.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}:{line}: {key}: {message}")]
pub struct ConfigError {
    pub file: String,
    pub line: usize,
    pub key: String,
    pub message: String,
}

/// What a node is for: which pipeline-wide flags it gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StageKind {
    Camera,
    SlowEncoder,
    FastEncoder,
    Fuser,
    Policy,
    /// Any other program: it gets only the node's own `args`.
    Other,
}

impl StageKind {
    fn from_binary(name: &str) -> Self {
        match name {
            "camera" => Self::Camera,
            "slow-encoder" => Self::SlowEncoder,
            "fast-encoder" => Self::FastEncoder,
            "fuser" => Self::Fuser,
            "policy" => Self::Policy,
            _ => Self::Other,
        }
    }

    /// Whether it takes the pipeline flags (`--namespace`, `--mode`, …).
    pub fn is_pipeline_stage(self) -> bool {
        self != Self::Other
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    Never,
    OnFailure,
    Always,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    Realtime,
    Lockstep,
    Naive,
    /// VGGT in line inside the fast encoder (the paper's measurement): slow-encoder nodes are not
    /// started.
    Inline,
}

impl Mode {
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Realtime => "realtime",
            Self::Lockstep => "lockstep",
            Self::Naive => "naive",
            Self::Inline => "inline",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    Sim,
    Replay,
    Synthetic,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    pipeline: RawPipeline,
    nodes: Vec<RawNode>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPipeline {
    namespace: Spanned<String>,
    #[serde(default = "default_mode")]
    mode: Mode,
    #[serde(default = "default_tau")]
    tau: Spanned<i64>,
    #[serde(default = "default_views")]
    views: Spanned<u32>,
    #[serde(default = "default_height")]
    height: Spanned<u32>,
    #[serde(default = "default_width")]
    width: Spanned<u32>,
    #[serde(default = "default_rate")]
    rate_hz: Spanned<f64>,
    #[serde(default)]
    seed: u64,
    /// Seconds; 0 = until SIGINT/SIGTERM.
    #[serde(default = "zero_seconds")]
    duration: Spanned<f64>,
    #[serde(default = "default_out")]
    out: String,
    /// Seconds a service may take to print `ready` (load weights, warm up).
    #[serde(default = "default_ready_timeout")]
    ready_timeout: f64,
    camera: RawCamera,
    #[serde(default)]
    models: RawModels,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCamera {
    source: Spanned<Source>,
    #[serde(default)]
    task: Option<Spanned<String>>,
    #[serde(default)]
    sim_seed: u64,
    #[serde(default)]
    replay: Option<Spanned<String>>,
    #[serde(default = "default_speed")]
    speed: f64,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawModels {
    #[serde(default)]
    preset: Option<Spanned<String>>,
    #[serde(default)]
    weights: Option<Spanned<BTreeMap<String, String>>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawNode {
    id: Spanned<String>,
    path: Spanned<String>,
    #[serde(default)]
    stage: Option<StageKind>,
    #[serde(default)]
    args: Vec<String>,
    #[serde(default)]
    env: BTreeMap<String, String>,
    #[serde(default = "no_inputs")]
    inputs: Spanned<Vec<String>>,
    #[serde(default)]
    cpu_affinity: Option<Spanned<Vec<usize>>>,
    #[serde(default = "default_policy")]
    restart_policy: RestartPolicy,
    #[serde(default = "default_max_restarts")]
    max_restarts: u32,
    #[serde(default = "default_restart_delay")]
    restart_delay: Spanned<f64>,
    #[serde(default = "default_max_restart_delay")]
    max_restart_delay: Spanned<f64>,
    #[serde(default = "default_restart_window")]
    restart_window: Spanned<f64>,
    #[serde(default = "default_health")]
    health_check_timeout: Spanned<f64>,
}

fn zero_seconds() -> Spanned<f64> {
    Spanned::new(0..0, 0.0)
}
fn no_inputs() -> Spanned<Vec<String>> {
    Spanned::new(0..0, Vec::new())
}
fn default_mode() -> Mode {
    Mode::Realtime
}
fn default_tau() -> Spanned<i64> {
    Spanned::new(0..0, 8)
}
fn default_views() -> Spanned<u32> {
    Spanned::new(0..0, 2)
}
fn default_height() -> Spanned<u32> {
    Spanned::new(0..0, 126)
}
fn default_width() -> Spanned<u32> {
    Spanned::new(0..0, 224)
}
fn default_rate() -> Spanned<f64> {
    Spanned::new(0..0, 10.0)
}
fn default_out() -> String {
    "runs/pipeline".into()
}
fn default_ready_timeout() -> f64 {
    120.0
}
fn default_speed() -> f64 {
    1.0
}
fn default_policy() -> RestartPolicy {
    RestartPolicy::OnFailure
}
fn default_max_restarts() -> u32 {
    5
}
fn default_restart_delay() -> Spanned<f64> {
    Spanned::new(0..0, 0.5)
}
fn default_max_restart_delay() -> Spanned<f64> {
    Spanned::new(0..0, 8.0)
}
fn default_restart_window() -> Spanned<f64> {
    Spanned::new(0..0, 60.0)
}
fn default_health() -> Spanned<f64> {
    Spanned::new(0..0, 5.0)
}

/// Camera settings, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub source: Source,
    pub task: String,
    pub sim_seed: u64,
    pub replay: Option<PathBuf>,
    pub speed: f64,
}

/// Pipeline-wide settings, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Pipeline {
    pub namespace: String,
    pub mode: Mode,
    pub tau: u64,
    pub views: u32,
    pub height: u32,
    pub width: u32,
    pub rate_hz: f64,
    pub seed: u64,
    pub duration: Option<Duration>,
    pub out: PathBuf,
    pub ready_timeout: Duration,
    pub camera: Camera,
    /// Frame readers outside the config (a session recorder), for the camera's subscriber wait.
    pub extra_frame_readers: usize,
}

/// One service, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    pub id: String,
    pub binary: PathBuf,
    pub stage: StageKind,
    pub args: Vec<String>,
    pub env: BTreeMap<String, String>,
    /// `node/output` sources this node reads.
    pub inputs: Vec<String>,
    pub cpu_affinity: Option<Vec<usize>>,
    pub restart_policy: RestartPolicy,
    pub max_restarts: u32,
    pub restart_delay: Duration,
    pub max_restart_delay: Duration,
    pub restart_window: Duration,
    pub health_check_timeout: Duration,
}

/// A checked config: ready to launch.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub file: String,
    pub pipeline: Pipeline,
    /// In start order: every node starts after the nodes that read its outputs.
    pub nodes: Vec<Node>,
}

/// Where bare binary names are looked up.
#[derive(Debug, Clone)]
pub struct Resolver {
    /// Folders searched first (the `r3dp` executable's own folder).
    pub dirs: Vec<PathBuf>,
    /// Relative paths (with a `/`) are relative to this folder (the config's).
    pub base: PathBuf,
}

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

    fn resolve(&self, name: &str) -> Result<PathBuf, String> {
        if name.contains('/') {
            let p = self.base.join(name);
            return if p.is_file() {
                Ok(p)
            } else {
                Err(format!("binary {} does not exist", p.display()))
            };
        }
        self.dirs
            .iter()
            .map(|d| d.join(name))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                format!(
                    "binary {name:?} not found next to the r3dp executable or on PATH (build the \
                     services with `cargo build --release --workspace`)"
                )
            })
    }
}

/// Cores this process may run on.
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Parses and checks `text` (the contents of `file`).
pub fn parse(file: &str, text: &str, resolver: &Resolver) -> Result<Config, ConfigError> {
    let line_of = |offset: usize| text[..offset.min(text.len())].matches('\n').count() + 1;
    let err = |span: std::ops::Range<usize>, key: &str, message: String| ConfigError {
        file: file.to_owned(),
        line: if span == (0..0) {
            0
        } else {
            line_of(span.start)
        },
        key: key.to_owned(),
        message,
    };
    let raw: RawConfig = toml::from_str(text).map_err(|e| {
        let span = e.span().unwrap_or(0..0);
        let msg = e.message().to_owned();
        // serde's messages name the key for unknown fields; use it as the key.
        let key = msg
            .strip_prefix("unknown field `")
            .and_then(|r| r.split('`').next())
            .unwrap_or("(syntax)")
            .to_owned();
        ConfigError {
            file: file.to_owned(),
            line: line_of(span.start),
            key,
            message: msg,
        }
    })?;
    let p = raw.pipeline;
    r3dp_schemas::Namespace::new(p.namespace.get_ref())
        .map_err(|e| err(p.namespace.span(), "pipeline.namespace", e.to_string()))?;
    if *p.tau.get_ref() < 1 {
        return Err(err(
            p.tau.span(),
            "pipeline.tau",
            format!("τ must be at least 1, got {}", p.tau.get_ref()),
        ));
    }
    for (v, key) in [(&p.height, "pipeline.height"), (&p.width, "pipeline.width")] {
        let x = *v.get_ref();
        if !x.is_multiple_of(14) || x < 32 {
            return Err(err(
                v.span(),
                key,
                format!("{x}: expected a multiple of 14, at least 32 (the patch models' grid)"),
            ));
        }
    }
    if !(1..=4).contains(p.views.get_ref()) {
        return Err(err(
            p.views.span(),
            "pipeline.views",
            format!("{}: expected 1..=4", p.views.get_ref()),
        ));
    }
    let rate = *p.rate_hz.get_ref();
    if !(rate > 0.0 && rate.is_finite()) {
        return Err(err(
            p.rate_hz.span(),
            "pipeline.rate_hz",
            format!("{rate}: expected > 0"),
        ));
    }
    let duration = *p.duration.get_ref();
    if !(duration >= 0.0 && duration.is_finite()) {
        return Err(err(
            p.duration.span(),
            "pipeline.duration",
            format!("{duration}: expected seconds ≥ 0 (0 = until interrupted)"),
        ));
    }
    if let Some(preset) = &p.models.preset
        && preset.get_ref() != "cpu"
    {
        return Err(err(
            preset.span(),
            "pipeline.models.preset",
            format!(
                "{:?}: the services run the CPU presets (\"cpu\"); the paper presets are for the \
                 perf harness (`r3dp-perf models --paper`)",
                preset.get_ref()
            ),
        ));
    }
    if let Some(w) = &p.models.weights {
        for (model, file_name) in w.get_ref() {
            let path = resolver.base.join(file_name);
            if !path.is_file() {
                return Err(err(
                    w.span(),
                    &format!("pipeline.models.weights.{model}"),
                    format!("weight file {} does not exist", path.display()),
                ));
            }
        }
        return Err(err(
            w.span(),
            "pipeline.models.weights",
            "loading checkpoints into the pipeline services is not implemented yet: they run \
             seeded random weights (remove the key)"
                .into(),
        ));
    }
    let cam = &p.camera;
    let views = *p.views.get_ref();
    let (height, width) = (*p.height.get_ref(), *p.width.get_ref());
    let task = cam
        .task
        .as_ref()
        .map_or("pick-place".to_owned(), |t| t.get_ref().clone());
    let mut replay = None;
    match cam.source.get_ref() {
        Source::Sim => {
            if let Some(t) = &cam.task {
                r3dp_sim::Task::parse(t.get_ref())
                    .map_err(|e| err(t.span(), "pipeline.camera.task", e.to_string()))?;
            }
            if views != 2 {
                return Err(err(
                    p.views.span(),
                    "pipeline.views",
                    format!("{views} views, but the simulator camera has 2 (head, front)"),
                ));
            }
        }
        Source::Replay => {
            let Some(r) = &cam.replay else {
                return Err(err(
                    cam.source.span(),
                    "pipeline.camera.replay",
                    "source = \"replay\" needs replay = \"FILE.mcap\"".into(),
                ));
            };
            let path = resolver.base.join(r.get_ref());
            let first =
                first_frame(&path).map_err(|m| err(r.span(), "pipeline.camera.replay", m))?;
            if first.num_views != views || first.height != height || first.width != width {
                return Err(err(
                    r.span(),
                    "pipeline.camera.replay",
                    format!(
                        "{} has {} views of {}×{}; the pipeline has {views} views of {width}×{height}",
                        path.display(),
                        first.num_views,
                        first.width,
                        first.height
                    ),
                ));
            }
            replay = Some(path);
        }
        Source::Synthetic => {}
    }
    if !(cam.speed >= 0.0 && cam.speed.is_finite()) {
        return Err(err(
            cam.source.span(),
            "pipeline.camera.speed",
            format!("{}: expected ≥ 0", cam.speed),
        ));
    }

    // Nodes.
    let cores = available_cores();
    let mut ids: HashMap<String, std::ops::Range<usize>> = HashMap::new();
    let mut nodes = Vec::new();
    for (i, n) in raw.nodes.iter().enumerate() {
        let key = |k: &str| format!("nodes[{i}].{k}");
        let id = n.id.get_ref();
        if id.is_empty() || id.contains('/') {
            return Err(err(
                n.id.span(),
                &key("id"),
                format!("{id:?}: must be non-empty, no `/`"),
            ));
        }
        if let Some(first) = ids.insert(id.clone(), n.id.span()) {
            return Err(err(
                n.id.span(),
                &key("id"),
                format!(
                    "duplicate id {id:?} (first at line {})",
                    line_of(first.start)
                ),
            ));
        }
        let binary = resolver
            .resolve(n.path.get_ref())
            .map_err(|m| err(n.path.span(), &key("path"), m))?;
        if let Some(a) = &n.cpu_affinity
            && let Some(&bad) = a.get_ref().iter().find(|&&c| c >= cores)
        {
            return Err(err(
                a.span(),
                &key("cpu_affinity"),
                format!(
                    "core {bad} does not exist: this machine has cores 0..{}",
                    cores - 1
                ),
            ));
        }
        for (v, k) in [
            (&n.restart_delay, "restart_delay"),
            (&n.max_restart_delay, "max_restart_delay"),
            (&n.restart_window, "restart_window"),
            (&n.health_check_timeout, "health_check_timeout"),
        ] {
            let x = *v.get_ref();
            if !(x > 0.0 && x.is_finite()) {
                return Err(err(v.span(), &key(k), format!("{x}: expected seconds > 0")));
            }
        }
        let stem = Path::new(n.path.get_ref())
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        nodes.push(Node {
            id: id.clone(),
            binary,
            stage: n.stage.unwrap_or_else(|| StageKind::from_binary(&stem)),
            args: n.args.clone(),
            env: n.env.clone(),
            inputs: n.inputs.get_ref().clone(),
            cpu_affinity: n.cpu_affinity.as_ref().map(|a| a.get_ref().clone()),
            restart_policy: n.restart_policy,
            max_restarts: n.max_restarts,
            restart_delay: Duration::from_secs_f64(*n.restart_delay.get_ref()),
            max_restart_delay: Duration::from_secs_f64(*n.max_restart_delay.get_ref()),
            restart_window: Duration::from_secs_f64(*n.restart_window.get_ref()),
            health_check_timeout: Duration::from_secs_f64(*n.health_check_timeout.get_ref()),
        });
    }
    if nodes.is_empty() {
        return Err(err(0..0, "nodes", "no nodes".into()));
    }
    for (i, n) in raw.nodes.iter().enumerate() {
        for input in n.inputs.get_ref() {
            let src = input.split('/').next().unwrap_or_default();
            if !ids.contains_key(src) || !input.contains('/') {
                return Err(err(
                    n.inputs.span(),
                    &format!("nodes[{i}].inputs"),
                    format!(
                        "{input:?}: expected \"<node id>/<output>\" naming a node of this config"
                    ),
                ));
            }
        }
    }
    let cameras = nodes
        .iter()
        .filter(|n| n.stage == StageKind::Camera)
        .count();
    if cameras != 1 {
        return Err(err(
            0..0,
            "nodes",
            format!("{cameras} camera nodes; a pipeline has exactly one"),
        ));
    }
    let order = start_order(&nodes);
    let mut nodes = order.into_iter().map(|i| nodes[i].clone()).collect();
    drop_slow_encoders_if_inline(p.mode, &mut nodes);
    Ok(Config {
        file: file.to_owned(),
        pipeline: Pipeline {
            namespace: p.namespace.get_ref().clone(),
            mode: p.mode,
            tau: *p.tau.get_ref() as u64,
            views,
            height,
            width,
            rate_hz: rate,
            seed: p.seed,
            duration: (duration > 0.0).then(|| Duration::from_secs_f64(duration)),
            out: PathBuf::from(&p.out),
            ready_timeout: Duration::from_secs_f64(p.ready_timeout.max(1.0)),
            camera: Camera {
                source: *cam.source.get_ref(),
                task,
                sim_seed: cam.sim_seed,
                replay,
                speed: cam.speed,
            },
            extra_frame_readers: 0,
        },
        nodes,
    })
}

fn first_frame(path: &Path) -> Result<r3dp_schemas::FrameHeader, String> {
    let rec = r3dp_recording::Recording::read(path).map_err(|e| e.to_string())?;
    let m = rec
        .on("/frames")
        .next()
        .ok_or_else(|| format!("{}: no /frames messages", path.display()))?;
    r3dp_sim::episode::decode_frame(path, 0, &m.data)
        .map(|(h, _)| h)
        .map_err(|e| e.to_string())
}

/// In inline mode the fast encoder runs VGGT itself: slow-encoder nodes are left out, and so are
/// the inputs that named them (the camera counts its frame readers from the inputs).
fn drop_slow_encoders_if_inline(mode: Mode, nodes: &mut Vec<Node>) {
    if mode != Mode::Inline {
        return;
    }
    let gone: Vec<String> = nodes
        .iter()
        .filter(|n| n.stage == StageKind::SlowEncoder)
        .map(|n| format!("{}/", n.id))
        .collect();
    nodes.retain(|n| n.stage != StageKind::SlowEncoder);
    for n in nodes.iter_mut() {
        n.inputs.retain(|i| !gone.iter().any(|g| i.starts_with(g)));
    }
}

/// Start order: a node starts after every node that reads its outputs, so no sample is published
/// before its readers are connected. The camera's own inputs (the action chunks) are the control
/// loop's feedback edge and do not count: the camera, which everything reads, starts last.
fn start_order(nodes: &[Node]) -> Vec<usize> {
    let id_of: HashMap<&str, usize> = nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (n.id.as_str(), i))
        .collect();
    // readers[p] = nodes that read p's outputs.
    let mut readers: Vec<Vec<usize>> = vec![Vec::new(); nodes.len()];
    for (c, n) in nodes.iter().enumerate() {
        if n.stage == StageKind::Camera {
            continue;
        }
        for input in &n.inputs {
            if let Some(&p) = input.split('/').next().and_then(|s| id_of.get(s))
                && p != c
            {
                readers[p].push(c);
            }
        }
    }
    let mut started = vec![false; nodes.len()];
    let mut order = Vec::new();
    while order.len() < nodes.len() {
        // Ready: all readers started. A cycle left after ignoring feedback: take file order.
        let next = (0..nodes.len())
            .find(|&i| !started[i] && readers[i].iter().all(|&r| started[r]))
            .or_else(|| (0..nodes.len()).find(|&i| !started[i]))
            .expect("an unstarted node remains");
        started[next] = true;
        order.push(next);
    }
    order
}

impl Config {
    /// Switches the pipeline mode, as if the file had said so. Switching to inline leaves the
    /// slow-encoder nodes out for good.
    pub fn set_mode(&mut self, mode: Mode) {
        self.pipeline.mode = mode;
        drop_slow_encoders_if_inline(mode, &mut self.nodes);
    }

    /// Reads and checks a config file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: path.display().to_string(),
            line: 0,
            key: "(file)".into(),
            message: e.to_string(),
        })?;
        let dir = path
            .parent()
            .map_or_else(|| PathBuf::from("."), Path::to_owned);
        parse(
            &path.display().to_string(),
            &text,
            &Resolver::standard(&dir),
        )
    }

    /// The command line of `node`: pipeline flags for its stage, then its own `args`.
    pub fn command_args(&self, node: &Node) -> Vec<String> {
        let p = &self.pipeline;
        let mut a = Vec::new();
        if node.stage.is_pipeline_stage() {
            a.extend(
                [
                    "--namespace",
                    &p.namespace,
                    "--mode",
                    p.mode.as_str(),
                    "--tau",
                    &p.tau.to_string(),
                    "--views",
                    &p.views.to_string(),
                    "--height",
                    &p.height.to_string(),
                    "--width",
                    &p.width.to_string(),
                    "--rate-hz",
                    &p.rate_hz.to_string(),
                    "--seed",
                    &p.seed.to_string(),
                ]
                .map(String::from),
            );
            a.push("--out".into());
            a.push(self.node_out(node).display().to_string());
        }
        if node.stage == StageKind::Camera {
            let readers = self
                .nodes
                .iter()
                .filter(|n| n.inputs.iter().any(|i| i == &format!("{}/frames", node.id)))
                .count()
                + p.extra_frame_readers;
            let c = &p.camera;
            let source = match c.source {
                Source::Sim => "sim",
                Source::Replay => "replay",
                Source::Synthetic => "synthetic",
            };
            a.extend(
                [
                    "--source",
                    source,
                    "--task",
                    &c.task,
                    "--sim-seed",
                    &c.sim_seed.to_string(),
                    "--speed",
                    &c.speed.to_string(),
                    "--wait-subscribers",
                    &readers.to_string(),
                ]
                .map(String::from),
            );
            if let Some(r) = &c.replay {
                a.push("--replay".into());
                a.push(r.display().to_string());
            }
        }
        a.extend(node.args.iter().cloned());
        a
    }

    /// The node's output folder (histograms, health file, logs).
    pub fn node_out(&self, node: &Node) -> PathBuf {
        self.pipeline.out.join(&node.id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolver(dir: &Path) -> Resolver {
        for b in ["camera", "slow-encoder", "fast-encoder", "fuser", "policy"] {
            std::fs::write(dir.join(b), "").unwrap();
        }
        Resolver {
            dirs: vec![dir.to_owned()],
            base: dir.to_owned(),
        }
    }

    const GOOD: &str = r#"
[pipeline]
namespace = "t"
tau = 4
[pipeline.camera]
source = "sim"

[[nodes]]
id = "camera"
path = "camera"
inputs = ["policy/actions"]

[[nodes]]
id = "slow"
path = "slow-encoder"
inputs = ["camera/frames"]

[[nodes]]
id = "fast"
path = "fast-encoder"
inputs = ["camera/frames", "slow/s3df"]

[[nodes]]
id = "fuser"
path = "fuser"
inputs = ["camera/frames", "fast/r3df"]

[[nodes]]
id = "policy"
path = "policy"
inputs = ["fuser/fused"]
"#;

    #[test]
    fn a_good_config_starts_readers_before_writers_and_the_camera_last() {
        let dir = tempfile::tempdir().unwrap();
        let c = parse("good.toml", GOOD, &resolver(dir.path())).unwrap();
        let order: Vec<_> = c.nodes.iter().map(|n| n.id.as_str()).collect();
        assert_eq!(order, ["policy", "fuser", "fast", "slow", "camera"]);
        let cam = c.nodes.last().unwrap();
        let args = c.command_args(cam).join(" ");
        assert!(
            args.contains("--wait-subscribers 3") && args.contains("--tau 4"),
            "{args}"
        );
    }

    fn bad(text: &str) -> ConfigError {
        let dir = tempfile::tempdir().unwrap();
        parse("bad.toml", text, &resolver(dir.path())).unwrap_err()
    }

    #[test]
    fn inline_mode_leaves_the_slow_encoder_out_and_the_camera_waits_for_one_reader_less() {
        let dir = tempfile::tempdir().unwrap();
        let from_file = parse(
            "inline.toml",
            &GOOD.replace("tau = 4", "tau = 4\nmode = \"inline\""),
            &resolver(dir.path()),
        )
        .unwrap();
        let mut switched = parse("good.toml", GOOD, &resolver(dir.path())).unwrap();
        switched.set_mode(Mode::Inline);
        for c in [&from_file, &switched] {
            let order: Vec<_> = c.nodes.iter().map(|n| n.id.as_str()).collect();
            assert_eq!(order, ["policy", "fuser", "fast", "camera"]);
            assert!(
                c.nodes
                    .iter()
                    .all(|n| n.inputs.iter().all(|i| !i.starts_with("slow/")))
            );
            let args = c.command_args(c.nodes.last().unwrap()).join(" ");
            assert!(
                args.contains("--wait-subscribers 2") && args.contains("--mode inline"),
                "{args}"
            );
        }
    }

    #[test]
    fn each_class_of_bad_config_names_file_line_and_key() {
        let e = bad(&GOOD.replace("tau = 4", "tau = 4\nfrobnicate = 1"));
        assert_eq!((e.line, e.key.as_str()), (5, "frobnicate"), "{e}");
        let e = bad(&GOOD.replace("tau = 4", "tau = 0"));
        assert_eq!((e.line, e.key.as_str()), (4, "pipeline.tau"), "{e}");
        let e = bad(&GOOD.replace("id = \"slow\"", "id = \"fast\""));
        assert!(
            e.message.contains("duplicate id") && e.key == "nodes[2].id",
            "{e}"
        );
        let e = bad(&GOOD.replace("path = \"fuser\"", "path = \"no-such-binary\""));
        assert!(
            e.message.contains("not found") && e.key == "nodes[3].path",
            "{e}"
        );
        let e = bad(&GOOD.replace(
            "path = \"policy\"",
            "path = \"policy\"\ncpu_affinity = [0, 4096]",
        ));
        assert!(
            e.message.contains("core 4096") && e.key == "nodes[4].cpu_affinity",
            "{e}"
        );
        let e = bad(&GOOD.replace("tau = 4", "tau = 4\nviews = 3"));
        assert!(
            e.message.contains("simulator camera has 2") && e.line == 5,
            "{e}"
        );
        let e = bad(&GOOD.replace("\"fuser/fused\"", "\"nobody/fused\""));
        assert!(e.key == "nodes[4].inputs", "{e}");
        let e = bad(&GOOD.replace("source = \"sim\"", "source = \"sim\"\ntask = \"juggle\""));
        assert!(
            e.message.contains("pick-place, stack-blocks, handover"),
            "{e}"
        );
        let e = bad(&GOOD.replace(
            "source = \"sim\"",
            "source = \"replay\"\nreplay = \"none.mcap\"",
        ));
        assert!(
            e.key == "pipeline.camera.replay" && e.message.contains("none.mcap"),
            "{e}"
        );
        let e = bad(&GOOD.replace("tau = 4", "tau = 4\nwidth = 100"));
        assert!(e.key == "pipeline.width", "{e}");
        let e = bad("[pipeline\nnamespace = 1");
        assert!(e.line == 1, "{e}");
        let s = e.to_string();
        assert!(s.starts_with("bad.toml:1: "), "{s}");
    }
}
