//! Pipeline configs: TOML in dora-rs's vocabulary (`nodes`, `id`, `path`, `args`, `env`, `inputs`,
//! `cpu_affinity`, `restart_policy`, `max_restarts`, `restart_delay`, `max_restart_delay`,
//! `restart_window`, `health_check_timeout`) plus one `[pipeline]` table — `r3dp_settings::Pipeline`,
//! the settings every service shares, checked by its own `validate`. Every problem is reported with
//! file, line and key.
//!
//! Modules: [`raw`] (the file's serde types and node defaults), the checks here, [`order`] (start
//! order, nodes a mode leaves out), [`resolve`] (where a node's program is).

mod order;
mod raw;
mod resolve;

pub use r3dp_settings::{Camera, Mode, Overrides, Pipeline, Source};
pub use raw::RestartPolicy;
pub use resolve::Resolver;

use r3dp_schemas::Stage;
use r3dp_settings::line_of_offset;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The embedded default: the simulator camera in closed loop, CPU presets, τ = 8, 20 s.
pub const DEFAULT_CONFIG: &str = include_str!("../../../../configs/default.toml");
/// The folder [`DEFAULT_CONFIG`] was built from.
const DEFAULT_CONFIG_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../configs");

/// A config problem, located.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}:{line}: {key}: {message}")]
pub struct ConfigError {
    pub file: String,
    /// 1-based; 0 when the key is not written in the file (a default or a command-line override).
    pub line: usize,
    pub key: String,
    pub message: String,
}

/// One service, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    pub id: String,
    /// The program: `r3dp` for a built-in service.
    pub binary: PathBuf,
    /// The built-in service this node runs (`path` names one), or `None` for another program.
    pub stage: Option<Stage>,
    /// The node's own arguments (a built-in service's options, e.g. `--frames 12`).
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
    /// Whether the pipeline stops when this node cannot be kept running. `required = false` lets a
    /// realtime pipeline go on without it — the slow encoder: the fast path runs on its last S3DF,
    /// or none — once it has failed more than `max_restarts` times (also at start-up), with the
    /// reason printed. In lockstep and naive modes every stage's output is waited for, so every
    /// node is required there ([`Config::required`]).
    pub required: bool,
    /// `realtime = true`: the SCHED_FIFO priority the service runs at, memory locked (its
    /// `realtime_priority`, default 50); the service warns and runs on where the OS refuses.
    pub realtime: Option<u8>,
}

/// A checked config: ready to launch.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Where it came from (for messages).
    pub file: String,
    /// The text it was parsed from (sessions embed it for replay).
    pub text: String,
    /// The shared settings, checked.
    pub pipeline: Pipeline,
    /// In start order: every node starts after the nodes that read its outputs.
    pub nodes: Vec<Node>,
    /// Frame readers outside the config (a session recorder), for the camera's subscriber wait.
    pub extra_frame_readers: usize,
}

/// Cores this process may run on.
pub fn available_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Parses and checks `text` (the contents of `file`).
pub fn parse(file: &str, text: &str, resolver: &Resolver) -> Result<Config, ConfigError> {
    let err = |key: &str, message: String| ConfigError {
        file: file.to_owned(),
        line: r3dp_settings::line_of(text, key).unwrap_or(0),
        key: key.to_owned(),
        message,
    };
    let raw: raw::RawConfig = toml::from_str(text).map_err(|e| {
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
            line: line_of_offset(text, span.start),
            key,
            message: msg,
        }
    })?;
    let mut pipeline = raw.pipeline;
    pipeline.resolve_paths(&resolver.base);
    pipeline.validate().map_err(|e| err(&e.key, e.message))?;
    let nodes = check_nodes(&raw.nodes, resolver, text, &err)?;
    let mut config = Config {
        file: file.to_owned(),
        text: text.to_owned(),
        pipeline,
        nodes,
        extra_frame_readers: 0,
    };
    config.arrange();
    Ok(config)
}

/// The node checks: ids unique, programs found, affinity on existing cores, times positive, inputs
/// naming nodes, one camera.
fn check_nodes(
    raw: &[raw::RawNode],
    resolver: &Resolver,
    text: &str,
    err: &dyn Fn(&str, String) -> ConfigError,
) -> Result<Vec<Node>, ConfigError> {
    if raw.is_empty() {
        return Err(err("nodes", "no nodes: a pipeline needs [[nodes]]".into()));
    }
    let cores = available_cores();
    let mut ids: HashMap<&str, usize> = HashMap::new();
    let mut nodes = Vec::new();
    for (i, n) in raw.iter().enumerate() {
        let key = |k: &str| format!("nodes[{i}].{k}");
        let id = n.id.get_ref();
        if id.is_empty() || id.contains('/') {
            return Err(err(
                &key("id"),
                format!("{id:?}: must be non-empty, no `/`"),
            ));
        }
        if let Some(first) = ids.insert(id, n.id.span().start) {
            return Err(err(
                &key("id"),
                format!(
                    "duplicate id {id:?} (first at line {})",
                    line_of_offset(text, first)
                ),
            ));
        }
        let stage = Stage::from_service_name(n.path.get_ref());
        let binary = match stage {
            Some(_) => resolver.r3dp(),
            None => resolver.resolve(n.path.get_ref()),
        }
        .map_err(|m| err(&key("path"), m))?;
        if let Some(a) = &n.cpu_affinity
            && let Some(&bad) = a.iter().find(|&&c| c >= cores)
        {
            return Err(err(
                &key("cpu_affinity"),
                format!(
                    "core {bad} does not exist: this machine has cores 0..{}",
                    cores - 1
                ),
            ));
        }
        for (x, k) in [
            (n.restart_delay, "restart_delay"),
            (n.max_restart_delay, "max_restart_delay"),
            (n.restart_window, "restart_window"),
            (n.health_check_timeout, "health_check_timeout"),
        ] {
            // Bounded: larger values do not fit a Duration.
            if !(x > 0.0 && x <= 1e9) {
                return Err(err(
                    &key(k),
                    format!("{x}: expected seconds > 0, at most 1e9"),
                ));
            }
        }
        if !(1..=99).contains(&n.realtime_priority) {
            return Err(err(
                &key("realtime_priority"),
                format!(
                    "{}: expected a SCHED_FIFO priority, 1 to 99",
                    n.realtime_priority
                ),
            ));
        }
        nodes.push(Node {
            id: id.clone(),
            binary,
            stage,
            args: n.args.clone(),
            env: n.env.clone(),
            inputs: n.inputs.clone(),
            cpu_affinity: n.cpu_affinity.clone(),
            restart_policy: n.restart_policy,
            max_restarts: n.max_restarts,
            restart_delay: Duration::from_secs_f64(n.restart_delay),
            max_restart_delay: Duration::from_secs_f64(n.max_restart_delay),
            restart_window: Duration::from_secs_f64(n.restart_window),
            health_check_timeout: Duration::from_secs_f64(n.health_check_timeout),
            required: n.required,
            realtime: n.realtime.then_some(n.realtime_priority as u8),
        });
    }
    for (i, n) in raw.iter().enumerate() {
        for input in &n.inputs {
            let src = input.split('/').next().unwrap_or_default();
            if !ids.contains_key(src) || !input.contains('/') {
                return Err(err(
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
        .filter(|n| n.stage == Some(Stage::Camera))
        .count();
    if cameras != 1 {
        return Err(err(
            "nodes",
            format!("{cameras} camera nodes; a pipeline has exactly one"),
        ));
    }
    Ok(nodes)
}

impl Config {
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

    /// The embedded default (`configs/default.toml`). Its file paths (the model bundle) resolve
    /// against the folder that file was built from, so `r3dp up` loads the same checkpoints as
    /// `r3dp up configs/default.toml`; the output folder stays relative to the working directory.
    /// A binary moved off its source tree gets the bundle check's "does not exist" error.
    pub fn embedded_default() -> Result<Self, ConfigError> {
        Self::embedded_with(&Resolver::standard(Path::new(DEFAULT_CONFIG_DIR)))
    }

    fn embedded_with(resolver: &Resolver) -> Result<Self, ConfigError> {
        parse("<embedded configs/default.toml>", DEFAULT_CONFIG, resolver)
    }

    /// Drops the model bundle: every network gets seeded random weights, and chunks are replanned
    /// every period (`receding`) — the presets the benchmarks and tests measure.
    pub fn with_random_weights(&mut self) -> &mut Self {
        self.pipeline.models.bundle = None;
        self.pipeline.execution = r3dp_settings::Execution::Receding;
        self
    }

    /// `path`'s config, or the embedded default.
    pub fn load_or_default(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            Some(p) => Self::load(p),
            None => Self::embedded_default(),
        }
    }

    /// Applies command-line overrides, re-running every check of the settings, and re-derives the
    /// nodes a mode leaves out.
    pub fn apply(&mut self, o: &Overrides) -> Result<(), ConfigError> {
        self.pipeline.apply(o).map_err(|e| ConfigError {
            file: self.file.clone(),
            line: 0,
            key: if o.keys().iter().any(|k| e.key.starts_with(k)) {
                format!("{} (overridden)", e.key)
            } else {
                e.key.clone()
            },
            message: e.message,
        })?;
        self.arrange();
        Ok(())
    }

    /// Start order, and the nodes the mode leaves out.
    fn arrange(&mut self) {
        let order = order::start_order(&self.nodes);
        self.nodes = order.into_iter().map(|i| self.nodes[i].clone()).collect();
        order::drop_slow_encoders_if_inline(self.pipeline.mode, &mut self.nodes);
    }

    /// The resolved settings the services are started with: `<out>/resolved.toml`.
    pub fn resolved_path(&self) -> PathBuf {
        self.pipeline.out.join("resolved.toml")
    }

    /// Writes [`Config::resolved_path`] (atomically).
    pub fn write_resolved(&self) -> Result<PathBuf, r3dp_telemetry::Error> {
        let path = self.resolved_path();
        let text = format!(
            "# The resolved settings of {} (overrides applied, paths absolute): what every service \
             of this run was started with.\n{}",
            self.file,
            self.pipeline.to_toml()
        );
        r3dp_telemetry::write_atomic(&path, text.as_bytes())?;
        Ok(path)
    }

    /// The command line of `node` (after its program): a built-in service gets its subcommand, the
    /// resolved config and its id (the camera also the number of frame readers), then its own `args`.
    pub fn command_args(&self, node: &Node) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(stage) = node.stage {
            a.extend([
                stage.service_name().to_owned(),
                "--config".into(),
                self.resolved_path().display().to_string(),
                "--node".into(),
                node.id.clone(),
            ]);
            if stage == Stage::Camera {
                let frames = format!("{}/frames", node.id);
                // A reader the run can do without is not waited for: it may never come up.
                let readers = self
                    .nodes
                    .iter()
                    .filter(|n| n.inputs.contains(&frames) && self.required(n))
                    .count()
                    + self.extra_frame_readers;
                a.extend(["--wait-subscribers".into(), readers.to_string()]);
            }
        }
        a.extend(node.args.iter().cloned());
        a
    }

    /// Whether the run must stop when `node` cannot be kept running: its `required`, except that
    /// only the realtime mode can run without a stage.
    pub fn required(&self, node: &Node) -> bool {
        node.required || self.pipeline.mode != r3dp_settings::Mode::Realtime
    }

    /// The node's output folder (histograms, health file, logs).
    pub fn node_out(&self, node: &Node) -> PathBuf {
        self.pipeline.node_out(&node.id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resolver(dir: &Path) -> Resolver {
        std::fs::write(dir.join("r3dp"), "").unwrap();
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

    /// The embedded default runs the shipped policy from any working directory (its bundle path
    /// resolves against `configs/`); the benchmarks' presets drop it.
    #[test]
    fn the_embedded_default_names_the_shipped_bundle_from_any_directory() {
        let dir = tempfile::tempdir().unwrap();
        let r = Resolver {
            base: PathBuf::from(DEFAULT_CONFIG_DIR),
            ..resolver(dir.path())
        };
        let mut c = Config::embedded_with(&r).unwrap();
        let b = c.pipeline.models.bundle.clone().expect("a bundle");
        assert!(b.is_absolute() && b.is_file(), "{}", b.display());
        assert!(b.ends_with("checkpoints/policy-r3dp-pick-place.safetensors"));
        assert_eq!(c.pipeline.execution, r3dp_settings::Execution::Chunk);
        c.with_random_weights();
        assert_eq!(c.pipeline.models.bundle, None);
        assert_eq!(c.pipeline.execution, r3dp_settings::Execution::Receding);
    }

    #[test]
    fn a_node_the_run_can_do_without_is_optional_only_in_realtime_and_then_not_waited_for() {
        let dir = tempfile::tempdir().unwrap();
        let text = GOOD.replace(
            "path = \"slow-encoder\"\n",
            "path = \"slow-encoder\"\nrequired = false\n",
        );
        let mut c = parse("optional.toml", &text, &resolver(dir.path())).unwrap();
        let slow = c.nodes.iter().find(|n| n.id == "slow").unwrap().clone();
        assert!(!slow.required);
        assert!(
            c.nodes
                .iter()
                .filter(|n| n.id != "slow")
                .all(|n| n.required)
        );
        let waits = |c: &Config| {
            let args = c.command_args(c.nodes.last().unwrap()).join(" ");
            args.rsplit(' ').next().unwrap().to_owned()
        };
        c.pipeline.mode = Mode::Realtime;
        assert!(!c.required(&slow));
        assert_eq!(
            waits(&c),
            "2",
            "the camera must not wait for a reader that may never come"
        );
        for mode in [Mode::Lockstep, Mode::Naive] {
            c.pipeline.mode = mode;
            assert!(c.required(&slow), "{mode:?} waits for every stage");
            assert_eq!(waits(&c), "3");
        }
        let bad = GOOD.replace(
            "path = \"slow-encoder\"\n",
            "path = \"slow-encoder\"\nrequired = \"no\"\n",
        );
        let e = parse("bad.toml", &bad, &resolver(dir.path())).unwrap_err();
        assert!(e.to_string().contains("bool"), "{e}");
    }

    #[test]
    fn a_realtime_node_gets_its_priority_and_a_priority_out_of_range_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let with = |extra: &str| {
            GOOD.replace(
                "path = \"fuser\"\n",
                &format!("path = \"fuser\"\n{extra}\n"),
            )
        };
        let c = parse("rt.toml", &with("realtime = true"), &resolver(dir.path())).unwrap();
        let fuser = c.nodes.iter().find(|n| n.id == "fuser").unwrap();
        assert_eq!(fuser.realtime, Some(50));
        assert!(
            c.nodes
                .iter()
                .filter(|n| n.id != "fuser")
                .all(|n| n.realtime.is_none())
        );
        let c = parse(
            "rt.toml",
            &with("realtime = true\nrealtime_priority = 80"),
            &resolver(dir.path()),
        )
        .unwrap();
        assert_eq!(
            c.nodes.iter().find(|n| n.id == "fuser").unwrap().realtime,
            Some(80)
        );
        for bad in ["realtime_priority = 0", "realtime_priority = 100"] {
            let e = parse("rt.toml", &with(bad), &resolver(dir.path())).unwrap_err();
            assert_eq!(e.key, "nodes[3].realtime_priority", "{e}");
            assert!(e.to_string().contains("1 to 99"), "{e}");
        }
    }

    #[test]
    fn a_good_config_starts_readers_before_writers_and_the_camera_last() {
        let dir = tempfile::tempdir().unwrap();
        let c = parse("good.toml", GOOD, &resolver(dir.path())).unwrap();
        let order: Vec<_> = c.nodes.iter().map(|n| n.id.as_str()).collect();
        assert_eq!(order, ["policy", "fuser", "fast", "slow", "camera"]);
        let cam = c.nodes.last().unwrap();
        assert_eq!(cam.binary, dir.path().join("r3dp"));
        let args = c.command_args(cam).join(" ");
        let resolved = c.resolved_path().display().to_string();
        assert_eq!(
            args,
            format!("camera --config {resolved} --node camera --wait-subscribers 3")
        );
        let fast = &c.nodes[2];
        assert_eq!(
            c.command_args(fast).join(" "),
            format!("fast-encoder --config {resolved} --node fast")
        );
    }

    #[test]
    fn the_resolved_settings_are_what_the_services_load() {
        let dir = tempfile::tempdir().unwrap();
        let text = GOOD.replace(
            "tau = 4",
            &format!("tau = 4\nout = \"{}\"", dir.path().display()),
        );
        let c = parse("good.toml", &text, &resolver(dir.path())).unwrap();
        let path = c.write_resolved().unwrap();
        assert_eq!(Pipeline::load(&path).unwrap(), c.pipeline);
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
        switched
            .apply(&Overrides {
                mode: Some(Mode::Inline),
                ..Overrides::default()
            })
            .unwrap();
        for c in [&from_file, &switched] {
            let order: Vec<_> = c.nodes.iter().map(|n| n.id.as_str()).collect();
            assert_eq!(order, ["policy", "fuser", "fast", "camera"]);
            assert!(
                c.nodes
                    .iter()
                    .all(|n| n.inputs.iter().all(|i| !i.starts_with("slow/")))
            );
            let args = c.command_args(c.nodes.last().unwrap()).join(" ");
            assert!(args.ends_with("--wait-subscribers 2"), "{args}");
            assert_eq!(c.pipeline.mode, Mode::Inline);
        }
    }

    #[test]
    fn overrides_are_checked_again_and_say_so() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = parse("good.toml", GOOD, &resolver(dir.path())).unwrap();
        let e = c
            .apply(&Overrides {
                tau: Some(0),
                ..Overrides::default()
            })
            .unwrap_err();
        assert_eq!(e.key, "pipeline.tau (overridden)", "{e}");
        // Replacing the camera runs the replay-geometry check.
        let e = c
            .apply(&Overrides {
                camera: Some(Camera {
                    source: Source::Replay,
                    replay: Some(dir.path().join("none.mcap")),
                    ..Camera::default()
                }),
                ..Overrides::default()
            })
            .unwrap_err();
        assert!(e.message.contains("none.mcap"), "{e}");
    }

    #[test]
    fn a_minimal_config_takes_every_default() {
        let dir = tempfile::tempdir().unwrap();
        let text = "[pipeline]\ntau = 2\n\n[[nodes]]\nid = \"camera\"\npath = \"camera\"\n";
        let c = parse("min.toml", text, &resolver(dir.path())).unwrap();
        assert_eq!(
            c.pipeline,
            Pipeline {
                tau: 2,
                ..Pipeline::default()
            }
        );
    }

    #[test]
    fn each_class_of_bad_config_names_file_line_and_key() {
        let e = bad(&GOOD.replace("tau = 4", "tau = 4\nfrobnicate = 1"));
        assert_eq!((e.line, e.key.as_str()), (5, "frobnicate"), "{e}");
        let e = bad(&GOOD.replace("tau = 4", "tau = 0"));
        assert_eq!((e.line, e.key.as_str()), (4, "pipeline.tau"), "{e}");
        let e = bad(&GOOD.replace("id = \"slow\"", "id = \"fast\""));
        assert!(
            e.message.contains("duplicate id") && e.key == "nodes[2].id" && e.line == 19,
            "{e}"
        );
        let e = bad(&GOOD.replace("path = \"fuser\"", "path = \"no-such-binary\""));
        assert!(
            e.message.contains("not found") && e.key == "nodes[3].path" && e.line == 25,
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
            e.message.contains("pick-place, stack-blocks, handover") && e.line == 7,
            "{e}"
        );
        let e = bad(&GOOD.replace(
            "source = \"sim\"",
            "source = \"replay\"\nreplay = \"none.mcap\"",
        ));
        assert!(
            e.key == "pipeline.camera.replay" && e.message.contains("none.mcap") && e.line == 7,
            "{e}"
        );
        let e = bad(&GOOD.replace("tau = 4", "tau = 4\nwidth = 100"));
        assert!(e.key == "pipeline.width" && e.line == 5, "{e}");
        let e = bad("[pipeline\nnamespace = 1");
        assert!(e.line == 1, "{e}");
        let s = e.to_string();
        assert!(s.starts_with("bad.toml:1: "), "{s}");
        let e = bad("[pipeline]\n");
        assert_eq!(e.key, "nodes", "{e}");
    }
}
