//! The pipeline's settings: one serde type with one default per key and one [`Pipeline::validate`],
//! shared by the supervisor (which reads them from the `[pipeline]` table of a config) and by every
//! service (which is started with the resolved config file and its node id, never with re-serialised
//! flags). Overrides from a command line go through [`Pipeline::apply`], which re-runs every check.
//!
//! Adding a setting is one field here, its default in `Default`, and its check in `validate`.
//!
//! ```
//! let p = r3dp_settings::Pipeline::from_toml("[pipeline]\ntau = 4\n").unwrap();
//! assert_eq!((p.tau, p.height, p.width), (4, 126, 224)); // every other key has its default
//! p.validate().unwrap();
//! ```

mod locate;

pub use locate::line_of;

use r3dp_schemas::{Delivery, Namespace, Stream};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A setting that fails its check: the dotted key (`pipeline.tau`) and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{key}: {message}")]
pub struct SettingsError {
    /// Dotted key, e.g. `pipeline.camera.replay`.
    pub key: String,
    /// What is wrong and what was expected.
    pub message: String,
}

fn bad(key: &str, message: impl Into<String>) -> SettingsError {
    SettingsError {
        key: key.to_owned(),
        message: message.into(),
    }
}

/// How the fast and slow systems cooperate (`design.md` §2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Deployment: the fast encoder never waits (but at an episode start); a late S3DF is replayed
    /// onto the trained chain when it arrives, within `rebase_max_age` (`r3dp_models::afsc`).
    #[default]
    Realtime,
    /// Deterministic: key frames are every τ-th frame of each episode, the fast encoder waits for
    /// their S3DF, every stream is lossless, and a simulator camera runs on simulated time.
    Lockstep,
    /// VGGT on every frame, no TFPNet (DP+VGGT); deterministic like lockstep.
    Naive,
    /// The paper's measurement setup: VGGT in line inside the fast encoder on the key frames
    /// (every τ-th frame of each episode), TFPNet on the others; no slow-encoder process.
    Inline,
}

impl Mode {
    /// The config's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Realtime => "realtime",
            Self::Lockstep => "lockstep",
            Self::Naive => "naive",
            Self::Inline => "inline",
        }
    }

    /// Lossless end to end, fixed key frames, simulated time: the same inputs give the same outputs
    /// on any machine at any speed.
    pub fn is_deterministic(self) -> bool {
        matches!(self, Self::Lockstep | Self::Naive)
    }
}

/// How the camera executes the policy's action chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Execution {
    /// Replan every control period: one frame (and one inference) per period; each period applies
    /// the newest chunk's due step. What the random-weight presets and their goldens use.
    #[default]
    Receding,
    /// As the policies are trained (Diffusion Policy's `n_action_steps`): one observation frame per
    /// chunk, whose first `n_action_steps` steps are executed, one per control period, before the
    /// next observation. A frame is then one inference, so τ counts inferences (the paper's τ table).
    /// The simulator camera only; a replay publishes its frames as recorded (a session recorded
    /// with chunk execution already has one frame per chunk).
    Chunk,
}

impl Execution {
    /// The config's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Receding => "receding",
            Self::Chunk => "chunk",
        }
    }
}

/// Where the camera's frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    /// The built-in simulator, closed loop.
    #[default]
    Sim,
    /// MCAP recordings (`replay = FILE|DIR`).
    Replay,
    /// A deterministic moving pattern with a fixed two-camera rig (tests).
    Synthetic,
    /// Another process publishes the frames (the Python client in `shared/python/`, a robot's
    /// driver) and takes the action chunks; the camera node only watches the stream: it is ready at
    /// once, reports a silence of `external_timeout` seconds, and counts frames, chunks and stale
    /// steps as the camera does.
    External,
}

impl Source {
    /// The config's spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::Replay => "replay",
            Self::Synthetic => "synthetic",
            Self::External => "external",
        }
    }
}

/// `[pipeline.camera]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Camera {
    /// Frame source.
    pub source: Source,
    /// Simulator task (`source = "sim"`): pick-place, stack-blocks, handover.
    pub task: String,
    /// Seed of the first simulated episode; each reset takes the next.
    pub sim_seed: u64,
    /// Recording(s) to replay (`source = "replay"`): an MCAP file or a folder of them, relative to
    /// the config's folder.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub replay: Option<PathBuf>,
    /// Replay speed: 1 = the recorded rate, 2 = twice as fast, 0 = as fast as the pipeline takes.
    pub speed: f64,
    /// `source = "external"`: seconds without a frame after which the camera node reports that the
    /// external source is silent (a warning and a count, not a failure: a robot may pause).
    pub external_timeout: f64,
}

impl Default for Camera {
    fn default() -> Self {
        Self {
            source: Source::Sim,
            task: "pick-place".into(),
            sim_seed: 0,
            replay: None,
            speed: 1.0,
            external_timeout: 5.0,
        }
    }
}

/// `[pipeline.models]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Models {
    /// Model sizes: `cpu` (the services' presets; the paper presets are for the perf harness).
    pub preset: String,
    /// A trained policy bundle, relative to the config's folder: the policy's weights (`r3dp train
    /// export`) with their `.json` beside them (variant, normalisers, the settings it was trained
    /// with), and the teacher VGGT and TFPNet files that description names, looked up in the same
    /// folder. Every service loads its part; `r3dp check` and each service at start-up refuse a
    /// bundle that does not fit the pipeline. Without it every network has seeded random weights.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bundle: Option<PathBuf>,
    /// Trained weights of the slow encoder's VGGT (the teacher, `r3dp train export`), relative to the
    /// config's folder; must be the `cpu-small` architecture. Without it VGGT has seeded weights.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vggt: Option<PathBuf>,
    /// Trained weights of the fast encoder's TFPNet (`r3dp train tfpnet`, then `r3dp train
    /// export`), relative to the config's folder; the `cpu-small` architecture, distilled from the
    /// VGGT that `vggt` names (its features are TFPNet's input). Without it TFPNet has seeded weights.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tfpnet: Option<PathBuf>,
}

impl Default for Models {
    fn default() -> Self {
        Self {
            preset: "cpu".into(),
            bundle: None,
            vggt: None,
            tfpnet: None,
        }
    }
}

/// `[pipeline]`: every setting the services share.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Pipeline {
    /// Isolates iceoryx2 resources of concurrent pipelines.
    pub namespace: String,
    /// Cooperation mode.
    pub mode: Mode,
    /// Key-frame period τ in frames (naive mode: every frame is a key frame).
    pub tau: u64,
    /// Realtime: observations an S3DF may arrive late and still be rebased onto (the fast encoder
    /// replays TFPNet's chain from that key frame's kept images, one pass per observation since
    /// it: `r3dp_models::afsc`); older ones are dropped and counted. 0: only on-time S3DFs. 0..=64.
    pub rebase_max_age: u64,
    /// Views per frame.
    pub views: u32,
    /// Image height, a multiple of 14 (the patch models' grid) from 32 to 8190.
    pub height: u32,
    /// Image width, a multiple of 14 from 32 to 8190.
    pub width: u32,
    /// Proprioception values per frame (the simulator's: x, y, z, yaw, opening per arm).
    pub proprio_dim: u32,
    /// Action values per step (the simulator's: x, y, z, yaw, grip per arm).
    pub action_dim: u32,
    /// Camera rate in Hz (0.01 to 10000), also the action step period (the control rate; with
    /// chunk execution the camera observes once per `n_action_steps` periods).
    pub rate_hz: f64,
    /// How action chunks are executed: `receding` (replan every period) or `chunk`.
    pub execution: Execution,
    /// Steps of each chunk executed before the next observation (`execution = "chunk"`), 1..=8
    /// (the chunk's horizon); Diffusion Policy's and the paper's 8. Other than 8 with receding
    /// execution is refused: it would do nothing there.
    pub n_action_steps: u32,
    /// Seed of the random weights and the diffusion noise.
    pub seed: u64,
    /// Run time in seconds; 0 = until SIGINT/SIGTERM.
    pub duration: f64,
    /// Per-service logs, histograms and heartbeats (`<out>/<node id>/`), and the merged report.
    pub out: PathBuf,
    /// Seconds a service may take to print `ready` (build models, warm up).
    pub ready_timeout: f64,
    /// `[pipeline.camera]`.
    pub camera: Camera,
    /// `[pipeline.models]`.
    pub models: Models,
}

impl Default for Pipeline {
    fn default() -> Self {
        Self {
            namespace: "r3dp".into(),
            mode: Mode::Realtime,
            tau: 8,
            rebase_max_age: 8,
            views: 2,
            height: 126,
            width: 224,
            proprio_dim: r3dp_sim::PROPRIO_DIM as u32,
            action_dim: r3dp_sim::ACTION_DIM as u32,
            rate_hz: 10.0,
            execution: Execution::Receding,
            n_action_steps: 8,
            seed: 0,
            duration: 0.0,
            out: PathBuf::from("runs/pipeline"),
            ready_timeout: 120.0,
            camera: Camera::default(),
            models: Models::default(),
        }
    }
}

/// Command-line overrides of a checked config; [`Pipeline::apply`] re-runs every check.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Overrides {
    pub namespace: Option<String>,
    pub mode: Option<Mode>,
    pub tau: Option<u64>,
    /// Steps of each chunk executed before the next observation (chunk execution).
    pub n_action_steps: Option<u32>,
    pub seed: Option<u64>,
    /// Seconds; 0 = until interrupted.
    pub duration: Option<f64>,
    pub out: Option<PathBuf>,
    /// A whole camera section (replay replaces the config's source with the session).
    pub camera: Option<Camera>,
}

impl Overrides {
    /// The dotted keys this overrides (to tell an override's error from the file's).
    pub fn keys(&self) -> Vec<&'static str> {
        let mut k = Vec::new();
        for (set, key) in [
            (self.namespace.is_some(), "pipeline.namespace"),
            (self.mode.is_some(), "pipeline.mode"),
            (self.tau.is_some(), "pipeline.tau"),
            (self.n_action_steps.is_some(), "pipeline.n_action_steps"),
            (self.seed.is_some(), "pipeline.seed"),
            (self.duration.is_some(), "pipeline.duration"),
            (self.out.is_some(), "pipeline.out"),
            (self.camera.is_some(), "pipeline.camera"),
        ] {
            if set {
                k.push(key);
            }
        }
        k
    }
}

/// A file with a `[pipeline]` table; any other table (`nodes`) belongs to the supervisor.
#[derive(Deserialize)]
struct File {
    #[serde(default)]
    pipeline: Pipeline,
}

impl Pipeline {
    /// The `[pipeline]` table of a config's text (defaults for every missing key; unknown keys are
    /// errors). Checks nothing: call [`Pipeline::validate`].
    pub fn from_toml(text: &str) -> Result<Self, toml::de::Error> {
        Ok(toml::from_str::<File>(text)?.pipeline)
    }

    /// Reads the `[pipeline]` table of `path`, resolves its paths against the file's folder and
    /// checks it: what a service does with the config it is started with.
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut p = Self::from_toml(&text).map_err(|e| {
            let line = e.span().map_or(0, |s| line_of_offset(&text, s.start));
            format!("{}:{line}: {}", path.display(), e.message())
        })?;
        p.resolve_paths(path.parent().unwrap_or(Path::new(".")));
        p.validate().map_err(|e| {
            format!(
                "{}:{}: {e}",
                path.display(),
                line_of(&text, &e.key).unwrap_or(0)
            )
        })?;
        Ok(p)
    }

    /// The resolved settings as a config file's text (`[pipeline]` only), for the services.
    pub fn to_toml(&self) -> String {
        #[derive(Serialize)]
        struct Out<'a> {
            pipeline: &'a Pipeline,
        }
        toml::to_string(&Out { pipeline: self }).expect("settings serialise to TOML")
    }

    /// Makes the file paths (replay, model bundle) relative to `base` (the config's folder) absolute,
    /// so the resolved config means the same from any working directory.
    pub fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| {
            let joined = base.join(&*p);
            *p = std::path::absolute(&joined).unwrap_or(joined);
        };
        if let Some(r) = &mut self.camera.replay {
            fix(r);
        }
        if let Some(b) = &mut self.models.bundle {
            fix(b);
        }
        if let Some(v) = &mut self.models.vggt {
            fix(v);
        }
        if let Some(v) = &mut self.models.tfpnet {
            fix(v);
        }
    }

    /// Applies command-line overrides and checks the result again; on an error the settings are left
    /// as they were.
    pub fn apply(&mut self, o: &Overrides) -> Result<(), SettingsError> {
        let mut next = self.clone();
        next.set(o);
        next.validate()?;
        *self = next;
        Ok(())
    }

    fn set(&mut self, o: &Overrides) {
        if let Some(v) = &o.namespace {
            self.namespace = v.clone();
        }
        if let Some(v) = o.mode {
            self.mode = v;
        }
        if let Some(v) = o.tau {
            self.tau = v;
        }
        if let Some(v) = o.n_action_steps {
            self.n_action_steps = v;
        }
        if let Some(v) = o.seed {
            self.seed = v;
        }
        if let Some(v) = o.duration {
            self.duration = v;
        }
        if let Some(v) = &o.out {
            self.out = v.clone();
        }
        if let Some(v) = &o.camera {
            self.camera = v.clone();
        }
    }

    /// Every check, in key order; the first failure is returned.
    pub fn validate(&self) -> Result<(), SettingsError> {
        // Longest accepted time setting (31 years): larger ones do not fit a Duration.
        const MAX_SECONDS: f64 = 1e9;
        Namespace::new(&self.namespace).map_err(|e| bad("pipeline.namespace", e.to_string()))?;
        if self.tau < 1 {
            return Err(bad(
                "pipeline.tau",
                format!("τ must be at least 1, got {}", self.tau),
            ));
        }
        if !(1..=4).contains(&self.views) {
            return Err(bad(
                "pipeline.views",
                format!("{}: expected 1..=4", self.views),
            ));
        }
        for (x, key) in [
            (self.height, "pipeline.height"),
            (self.width, "pipeline.width"),
        ] {
            if !x.is_multiple_of(14) || !(32..=8190).contains(&x) {
                return Err(bad(
                    key,
                    format!(
                        "{x}: expected a multiple of 14 from 32 to 8190 (the patch models' grid; \
                         the frame header's largest side)"
                    ),
                ));
            }
        }
        for (x, key) in [
            (self.proprio_dim, "pipeline.proprio_dim"),
            (self.action_dim, "pipeline.action_dim"),
        ] {
            if x == 0 || x > 64 {
                return Err(bad(key, format!("{x}: expected 1..=64")));
            }
        }
        // Bounded, not just positive: the period 1/rate becomes a Duration.
        if !(0.01..=10_000.0).contains(&self.rate_hz) {
            return Err(bad(
                "pipeline.rate_hz",
                format!("{}: expected 0.01 to 10000 (Hz)", self.rate_hz),
            ));
        }
        if !(1..=8).contains(&self.n_action_steps) {
            return Err(bad(
                "pipeline.n_action_steps",
                format!(
                    "{}: expected 1..=8 (at most the chunk's horizon)",
                    self.n_action_steps
                ),
            ));
        }
        // Receding execution replans every period, so a chunk length there would be a silent no-op.
        // 8 (the default) is allowed: serde cannot tell it from an unset key.
        if self.execution == Execution::Receding && self.n_action_steps != 8 {
            return Err(bad(
                "pipeline.n_action_steps",
                format!(
                    "{}: applies to execution = \"chunk\" only; with execution = \"receding\" \
                     every period replans (set execution = \"chunk\", or leave n_action_steps \
                     unset or at 8)",
                    self.n_action_steps
                ),
            ));
        }
        if !(0.0..=MAX_SECONDS).contains(&self.duration) {
            return Err(bad(
                "pipeline.duration",
                format!(
                    "{}: expected seconds from 0 to 1e9 (0 = until interrupted)",
                    self.duration
                ),
            ));
        }
        if self.rebase_max_age > 64 {
            return Err(bad(
                "pipeline.rebase_max_age",
                format!(
                    "{}: expected 0..=64 observations (each one a TFPNet pass on a late rebase)",
                    self.rebase_max_age
                ),
            ));
        }
        if !(self.ready_timeout > 0.0 && self.ready_timeout <= MAX_SECONDS) {
            return Err(bad(
                "pipeline.ready_timeout",
                format!("{}: expected seconds > 0, at most 1e9", self.ready_timeout),
            ));
        }
        self.validate_models()?;
        self.validate_camera()
    }

    fn validate_models(&self) -> Result<(), SettingsError> {
        let m = &self.models;
        if m.preset != "cpu" {
            return Err(bad(
                "pipeline.models.preset",
                format!(
                    "{:?}: the services run the CPU presets (\"cpu\"); the paper presets are for the \
                     perf harness (`r3dp-perf models --paper`)",
                    m.preset
                ),
            ));
        }
        for (key, path, job) in [
            ("pipeline.models.vggt", &m.vggt, ("VGGT", "vggt")),
            ("pipeline.models.tfpnet", &m.tfpnet, ("TFPNet", "tfpnet")),
        ] {
            if let Some(v) = path
                && !v.is_file()
            {
                return Err(bad(
                    key,
                    format!(
                        "{} weights {} do not exist (make them with `r3dp train {}` and `r3dp train \
                         export`)",
                        job.0,
                        v.display(),
                        job.1
                    ),
                ));
            }
        }
        if let Some(b) = &m.bundle {
            if !b.is_file() {
                return Err(bad(
                    "pipeline.models.bundle",
                    format!(
                        "model bundle {} does not exist (make it with `r3dp train policy` and \
                         `r3dp train export`)",
                        b.display()
                    ),
                ));
            }
            for (key, set) in [
                ("pipeline.models.vggt", m.vggt.is_some()),
                ("pipeline.models.tfpnet", m.tfpnet.is_some()),
            ] {
                if set {
                    return Err(bad(
                        key,
                        format!(
                            "the bundle {} names the frozen networks its policy was trained on; \
                             remove this key (another network would feed it features it never saw)",
                            b.display()
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    fn validate_camera(&self) -> Result<(), SettingsError> {
        let c = &self.camera;
        // 0, or a factor the replay's gap / speed Duration survives.
        if !(c.speed == 0.0 || (1e-3..=1e6).contains(&c.speed)) {
            return Err(bad(
                "pipeline.camera.speed",
                format!(
                    "{}: expected 0 (as fast as possible) or 0.001 to 1e6",
                    c.speed
                ),
            ));
        }
        match c.source {
            Source::Sim => {
                r3dp_sim::Task::parse(&c.task)
                    .map_err(|e| bad("pipeline.camera.task", e.to_string()))?;
                let (views, proprio, action) =
                    (2, r3dp_sim::PROPRIO_DIM as u32, r3dp_sim::ACTION_DIM as u32);
                if self.views != views {
                    return Err(bad(
                        "pipeline.views",
                        format!(
                            "{} views, but the simulator camera has {views} (head, front)",
                            self.views
                        ),
                    ));
                }
                if self.proprio_dim != proprio || self.action_dim != action {
                    return Err(bad(
                        "pipeline.proprio_dim",
                        format!(
                            "the simulator has {proprio} proprio and {action} action values; the \
                             pipeline has {} and {}",
                            self.proprio_dim, self.action_dim
                        ),
                    ));
                }
            }
            Source::Replay => {
                let Some(path) = &c.replay else {
                    return Err(bad(
                        "pipeline.camera.replay",
                        "source = \"replay\" needs replay = \"FILE.mcap\" (or a folder of them)",
                    ));
                };
                let first =
                    first_replay_frame(path).map_err(|m| bad("pipeline.camera.replay", m))?;
                if (
                    first.num_views,
                    first.height,
                    first.width,
                    first.proprio_len,
                ) != (self.views, self.height, self.width, self.proprio_dim)
                {
                    return Err(bad(
                        "pipeline.camera.replay",
                        format!(
                            "{} has {} views of {}×{} with {} proprio values; the pipeline has {} \
                             views of {}×{} with {}",
                            path.display(),
                            first.num_views,
                            first.width,
                            first.height,
                            first.proprio_len,
                            self.views,
                            self.width,
                            self.height,
                            self.proprio_dim
                        ),
                    ));
                }
            }
            Source::Synthetic => {}
            Source::External => {
                if !(0.1..=3600.0).contains(&c.external_timeout) {
                    return Err(bad(
                        "pipeline.camera.external_timeout",
                        format!("{}: expected 0.1 to 3600 seconds", c.external_timeout),
                    ));
                }
            }
        }
        Ok(())
    }

    /// τ as used: 1 in naive mode, where every frame is a key frame.
    pub fn key_period(&self) -> u64 {
        if self.mode == Mode::Naive {
            1
        } else {
            self.tau
        }
    }

    /// Delivery of `stream` in this mode: the deterministic modes are lossless end to end.
    pub fn delivery(&self, stream: Stream) -> Delivery {
        if self.mode.is_deterministic() {
            r3dp_schemas::DETERMINISTIC_DELIVERY
        } else {
            stream.realtime_delivery()
        }
    }

    /// The validated namespace.
    pub fn ns(&self) -> Result<Namespace, SettingsError> {
        Namespace::new(&self.namespace).map_err(|e| bad("pipeline.namespace", e.to_string()))
    }

    /// The run time, `None` = until interrupted.
    pub fn run_time(&self) -> Option<Duration> {
        (self.duration > 0.0).then(|| Duration::from_secs_f64(self.duration))
    }

    /// The camera control period.
    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.rate_hz)
    }

    /// Time between frames: the control period, or with chunk execution `n_action_steps` of them
    /// (one observation per chunk). A stage's output is late (a deadline miss) when it is not done
    /// before the next frame is captured.
    pub fn frame_period(&self) -> Duration {
        match self.execution {
            Execution::Receding => self.period(),
            Execution::Chunk => self.period() * self.n_action_steps,
        }
    }

    /// The output folder of node `id`.
    pub fn node_out(&self, id: &str) -> PathBuf {
        self.out.join(id)
    }
}

/// The first recorded frame's header of a replay source (a file, or the first file of a folder).
fn first_replay_frame(path: &Path) -> Result<r3dp_schemas::FrameHeader, String> {
    let file = replay_files(path)?.remove(0);
    let m = r3dp_recording::first_message(&file, "/frames")
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("{}: no /frames messages", file.display()))?;
    r3dp_sim::episode::decode_frame(&file, 0, &m.data)
        .map(|(h, _)| h)
        .map_err(|e| e.to_string())
}

/// The MCAP files a replay source names: the file itself, or a folder's `*.mcap` in name order.
pub fn replay_files(path: &Path) -> Result<Vec<PathBuf>, String> {
    if path.is_dir() {
        let mut v: Vec<_> = std::fs::read_dir(path)
            .map_err(|e| format!("reading {}: {e}", path.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
            .collect();
        v.sort();
        if v.is_empty() {
            return Err(format!("{}: no .mcap files", path.display()));
        }
        Ok(v)
    } else if path.is_file() {
        Ok(vec![path.to_owned()])
    } else {
        Err(format!("{} does not exist", path.display()))
    }
}

/// 1-based line of a byte offset in `text`.
pub fn line_of_offset(text: &str, offset: usize) -> usize {
    text[..offset.min(text.len())].matches('\n').count() + 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_minimal_config_takes_every_default() {
        let p = Pipeline::from_toml("[pipeline]\nnamespace = \"x\"\n").unwrap();
        assert_eq!(
            p,
            Pipeline {
                namespace: "x".into(),
                ..Pipeline::default()
            }
        );
        p.validate().unwrap();
        assert_eq!(Pipeline::from_toml("").unwrap(), Pipeline::default());
    }

    #[test]
    fn the_resolved_text_reads_back_to_the_same_settings() {
        let mut p = Pipeline {
            mode: Mode::Lockstep,
            tau: 3,
            duration: 2.5,
            ..Pipeline::default()
        };
        p.camera.replay = Some("/tmp/x.mcap".into());
        assert_eq!(Pipeline::from_toml(&p.to_toml()).unwrap(), p);
    }

    #[test]
    fn each_check_names_its_key() {
        let key = |f: &dyn Fn(&mut Pipeline)| {
            let mut p = Pipeline::default();
            f(&mut p);
            p.validate().unwrap_err().key
        };
        assert_eq!(key(&|p| p.tau = 0), "pipeline.tau");
        assert_eq!(key(&|p| p.width = 100), "pipeline.width");
        assert_eq!(key(&|p| p.height = 28), "pipeline.height");
        assert_eq!(key(&|p| p.views = 3), "pipeline.views");
        assert_eq!(key(&|p| p.views = 0), "pipeline.views");
        assert_eq!(key(&|p| p.rate_hz = 0.0), "pipeline.rate_hz");
        // Values whose Durations would overflow (a panic in `period()` / `run_time()` before).
        assert_eq!(key(&|p| p.rate_hz = 1e-30), "pipeline.rate_hz");
        assert_eq!(key(&|p| p.rate_hz = f64::NAN), "pipeline.rate_hz");
        assert_eq!(key(&|p| p.duration = 1e300), "pipeline.duration");
        assert_eq!(key(&|p| p.ready_timeout = 1e300), "pipeline.ready_timeout");
        assert_eq!(key(&|p| p.rebase_max_age = 65), "pipeline.rebase_max_age");
        assert_eq!(key(&|p| p.width = 14 * 1000), "pipeline.width");
        assert_eq!(key(&|p| p.duration = -1.0), "pipeline.duration");
        assert_eq!(key(&|p| p.namespace = "a b".into()), "pipeline.namespace");
        assert_eq!(
            key(&|p| p.models.preset = "paper".into()),
            "pipeline.models.preset"
        );
        assert_eq!(
            key(&|p| p.camera.task = "juggle".into()),
            "pipeline.camera.task"
        );
        assert_eq!(key(&|p| p.camera.speed = -1.0), "pipeline.camera.speed");
        assert_eq!(key(&|p| p.camera.speed = 1e-300), "pipeline.camera.speed");
        assert_eq!(
            key(&|p| p.camera.source = Source::Replay),
            "pipeline.camera.replay"
        );
        assert_eq!(
            key(&|p| p.models.bundle = Some("/nonexistent.safetensors".into())),
            "pipeline.models.bundle"
        );
        let mut p = Pipeline::default();
        p.camera.source = Source::Synthetic;
        p.views = 3;
        p.validate().unwrap();
    }

    /// The file checks here; whether the bundle fits the pipeline is the services' check
    /// (`r3dp_pipeline::bundle`), which reads the weights.
    #[test]
    fn a_bundle_is_resolved_and_excludes_separate_frozen_networks() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("r3dp.safetensors"), b"x").unwrap();
        let mut p =
            Pipeline::from_toml("[pipeline.models]\nbundle = \"r3dp.safetensors\"\n").unwrap();
        p.resolve_paths(dir.path());
        assert!(p.models.bundle.as_ref().unwrap().is_absolute());
        p.validate().unwrap();
        std::fs::write(dir.path().join("t.safetensors"), b"x").unwrap();
        p.models.tfpnet = Some(dir.path().join("t.safetensors"));
        let e = p.validate().unwrap_err();
        assert_eq!(e.key, "pipeline.models.tfpnet");
        assert!(e.message.contains("remove this key"), "{e}");
    }

    #[test]
    fn chunk_execution_is_spelled_and_its_steps_bounded() {
        let p =
            Pipeline::from_toml("[pipeline]\nexecution = \"chunk\"\nn_action_steps = 4\n").unwrap();
        assert_eq!((p.execution, p.n_action_steps), (Execution::Chunk, 4));
        assert_eq!(Pipeline::default().execution, Execution::Receding);
        for bad_steps in [0, 9] {
            let q = Pipeline {
                n_action_steps: bad_steps,
                ..Pipeline::default()
            };
            assert_eq!(q.validate().unwrap_err().key, "pipeline.n_action_steps");
        }
        // Steps per chunk mean nothing when every period replans: refused, not ignored.
        let receding = |steps: &str| {
            Pipeline::from_toml(&format!("[pipeline]\nn_action_steps = {steps}\n"))
                .unwrap()
                .validate()
        };
        let e = receding("4").unwrap_err();
        assert_eq!(e.key, "pipeline.n_action_steps");
        assert!(e.message.contains("execution = \"chunk\""), "{e}");
        receding("8").unwrap();
        assert!(Pipeline::from_toml("[pipeline]\nexecution = \"replan\"\n").is_err());
        let q = Pipeline {
            execution: Execution::Chunk,
            ..Pipeline::default()
        };
        q.validate().unwrap();
    }

    #[test]
    fn vggt_weights_are_resolved_and_must_exist() {
        let dir = tempfile::tempdir().unwrap();
        let mut p =
            Pipeline::from_toml("[pipeline.models]\nvggt = \"teacher.safetensors\"\n").unwrap();
        p.resolve_paths(dir.path());
        assert!(p.models.vggt.as_ref().unwrap().is_absolute());
        let e = p.validate().unwrap_err();
        assert_eq!(e.key, "pipeline.models.vggt");
        assert!(e.message.contains("do not exist"), "{e}");
        std::fs::write(dir.path().join("teacher.safetensors"), b"x").unwrap();
        p.validate().unwrap();
        let mut p =
            Pipeline::from_toml("[pipeline.models]\ntfpnet = \"fast.safetensors\"\n").unwrap();
        p.resolve_paths(dir.path());
        let e = p.validate().unwrap_err();
        assert_eq!(e.key, "pipeline.models.tfpnet");
        assert!(e.message.contains("r3dp train tfpnet"), "{e}");
    }

    #[test]
    fn overrides_are_checked_like_the_file() {
        let mut p = Pipeline::default();
        let e = p
            .apply(&Overrides {
                tau: Some(0),
                ..Overrides::default()
            })
            .unwrap_err();
        assert_eq!(e.key, "pipeline.tau");
        assert_eq!(p, Pipeline::default(), "a failed override changes nothing");
        for (steps, ok) in [(0, false), (4, true), (9, false)] {
            let o = Overrides {
                n_action_steps: Some(steps),
                ..Overrides::default()
            };
            assert_eq!(o.keys(), ["pipeline.n_action_steps"]);
            let mut q = Pipeline {
                execution: Execution::Chunk,
                ..Pipeline::default()
            };
            match q.apply(&o) {
                Ok(()) => assert!(ok && q.n_action_steps == steps, "{steps}"),
                Err(e) => assert!(!ok && e.key == "pipeline.n_action_steps", "{steps}: {e}"),
            }
        }
        let replay = Camera {
            source: Source::Replay,
            replay: Some("/nonexistent.mcap".into()),
            ..Camera::default()
        };
        let e = p
            .apply(&Overrides {
                camera: Some(replay),
                ..Overrides::default()
            })
            .unwrap_err();
        assert!(e.message.contains("does not exist"), "{e}");
    }

    #[test]
    fn unknown_keys_and_wrong_types_are_errors() {
        assert!(Pipeline::from_toml("[pipeline]\nfrobnicate = 1\n").is_err());
        assert!(Pipeline::from_toml("[pipeline]\ntau = -1\n").is_err());
        assert!(Pipeline::from_toml("[pipeline]\nmode = \"fast\"\n").is_err());
        assert!(Pipeline::from_toml("[pipeline.camera]\nsorce = \"sim\"\n").is_err());
    }

    #[test]
    fn load_reports_file_line_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("p.toml");
        std::fs::write(&f, "[pipeline]\nnamespace = \"a\"\ntau = 0\n").unwrap();
        let e = Pipeline::load(&f).unwrap_err();
        assert!(
            e.ends_with(":3: pipeline.tau: τ must be at least 1, got 0"),
            "{e}"
        );
    }
}
