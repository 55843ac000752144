//! The built-in tabletop simulator: a closed-loop environment that runs here, fast and deterministic,
//! for the default demo, training data, replay fixtures and evaluation (the paper uses RoboTwin).
//!
//! * [`world`]: rapier3d physics (table, blocks, pads) and two Cartesian grippers;
//! * [`render`]: RGB-D cameras by ray casting the same shapes, with exact `K` and `T_cw`;
//! * [`task`]: pick-place, stack-blocks, handover — seeded spawns, success rules, step limits;
//! * [`expert`]: a scripted expert per task;
//! * [`episode`]: episodes as MCAP files and reading them back.

pub mod episode;
pub mod expert;
pub mod render;
pub mod task;
pub mod world;

pub use episode::{ActionNoise, Episode, EpisodeMeta, Perturber};
pub use expert::{ACTION_DIM, Expert};
pub use render::{Camera, Renderer, View};
pub use task::Task;
pub use world::World;

use r3dp_schemas::{FrameHeader, PixelFormat, SCHEMA_VERSION, WireHeader};
use std::path::{Path, PathBuf};

/// Proprioception values per frame (both arms).
pub const PROPRIO_DIM: usize = 2 * world::PROPRIO_PER_ARM;

/// Simulator errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("unknown task {name:?}; the tasks are: {known}")]
    UnknownTask { name: String, known: String },
    #[error("{what}: got {got}, expected {expected}")]
    Mismatch {
        what: String,
        got: String,
        expected: String,
    },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Recording(#[from] r3dp_recording::Error),
    #[error("{path}: not an R3DP episode: {why}")]
    NotAnEpisode { path: PathBuf, why: String },
    #[error(transparent)]
    Schema(#[from] r3dp_schemas::SchemaError),
}

/// Writes `path` through a temporary file in the same folder and renames it into place.
pub(crate) fn write_atomic(
    path: &Path,
    f: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
) -> Result<(), Error> {
    let tmp = path.with_extension("partial");
    let io = |source| Error::Io {
        path: path.to_owned(),
        source,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let result = (|| {
        let file = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(file);
        f(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    // A full disk (or any failure) leaves no half-written `.partial` behind.
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// Environment settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvConfig {
    pub width: u32,
    pub height: u32,
    /// Simulated seconds per control step (the camera period).
    pub control_dt: f32,
    pub shadows: bool,
    /// Draw the light's direction and the ambient level from the episode seed (off: the fixed light
    /// every earlier recording used). Varies the teacher's training images (#15).
    pub vary_light: bool,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            width: 224,
            height: 126,
            control_dt: 0.1,
            shadows: true,
            vary_light: false,
        }
    }
}

/// A task instance with its cameras: step it with actions, render it, read its state.
pub struct Env {
    pub task: Task,
    pub seed: u64,
    pub world: World,
    pub cameras: Vec<Camera>,
    pub renderer: Renderer,
    pub config: EnvConfig,
    /// Control steps since the reset.
    pub steps: u32,
}

impl Env {
    /// Spawns `task` for `seed`.
    pub fn new(task: Task, seed: u64, config: EnvConfig) -> Result<Self, Error> {
        if config.width < 8 || config.height < 8 || config.width > 4096 || config.height > 4096 {
            return Err(Error::Mismatch {
                what: "camera resolution".into(),
                got: format!("{}×{}", config.width, config.height),
                expected: "8..=4096 pixels per side".into(),
            });
        }
        let renderer = Renderer::for_episode(config.shadows, config.vary_light, seed);
        Ok(Self {
            task,
            seed,
            world: task.spawn(seed),
            cameras: render::default_rig(config.width, config.height),
            renderer,
            config,
            steps: 0,
        })
    }

    /// Starts a new episode with `seed`.
    pub fn reset(&mut self, seed: u64) {
        self.seed = seed;
        self.world = self.task.spawn(seed);
        self.renderer = Renderer::for_episode(self.config.shadows, self.config.vary_light, seed);
        self.steps = 0;
    }

    /// Applies one action (`[x, y, z, yaw, grip]` per arm, left then right) for one control period.
    pub fn step(&mut self, action: &[f32]) -> Result<(), Error> {
        if action.len() != ACTION_DIM {
            return Err(Error::Mismatch {
                what: "action length".into(),
                got: action.len().to_string(),
                expected: format!("{ACTION_DIM} (x, y, z, yaw, grip per arm)"),
            });
        }
        let cmd = [
            world::ArmCommand::decode(&action[..5], &self.world.grippers[0]),
            world::ArmCommand::decode(&action[5..], &self.world.grippers[1]),
        ];
        self.world.step(cmd, self.config.control_dt);
        self.steps += 1;
        Ok(())
    }

    /// Renders every camera.
    pub fn render(&self) -> Vec<View> {
        self.cameras
            .iter()
            .map(|c| self.renderer.render(&self.world, c))
            .collect()
    }

    /// Whether the task is solved.
    pub fn success(&self) -> bool {
        self.task.success(&self.world)
    }

    /// Whether the step limit is used up.
    pub fn timed_out(&self) -> bool {
        self.steps >= self.task.step_limit()
    }

    /// The frame header for the current state: geometry of every camera, planar RGB, proprio.
    pub fn frame_header(&self, frame_id: u64, t_capture_ns: u64) -> FrameHeader {
        let mut h = FrameHeader {
            frame_id,
            t_capture_ns,
            episode_seed: self.seed,
            num_views: self.cameras.len() as u32,
            height: self.config.height,
            width: self.config.width,
            pixel_format: PixelFormat::Rgb8Planar as u32,
            proprio_len: PROPRIO_DIM as u32,
            ..Default::default()
        };
        for (v, c) in self.cameras.iter().enumerate() {
            h.intrinsics[v] = c.k_row_major();
            h.extrinsics[v] = c.t_cw_row_major();
        }
        h.meta.schema_version = SCHEMA_VERSION;
        h.meta.header_bytes = size_of::<FrameHeader>() as u32;
        h.meta.payload_bytes = h.payload_bytes().unwrap_or(0) as u64;
        h
    }

    /// Writes the frame payload for `h`: the views' pixels, padding, then the proprio `f32`s.
    pub fn write_payload(&self, h: &FrameHeader, views: &[View], payload: &mut [u8]) {
        let vb = h.view_bytes();
        for (v, view) in views.iter().enumerate() {
            payload[v * vb..(v + 1) * vb].copy_from_slice(&view.rgb);
        }
        payload[h.pixel_bytes()..h.proprio_offset()].fill(0);
        let off = h.proprio_offset();
        for (j, x) in self.world.proprio().iter().enumerate() {
            payload[off + 4 * j..off + 4 * j + 4].copy_from_slice(&x.to_le_bytes());
        }
    }

    /// Header and payload of the current state as one frame.
    pub fn frame(&self, frame_id: u64, t_capture_ns: u64) -> (FrameHeader, Vec<u8>) {
        let h = self.frame_header(frame_id, t_capture_ns);
        let mut payload = vec![0; h.payload_bytes().expect("simulator headers are valid")];
        self.write_payload(&h, &self.render(), &mut payload);
        (h, payload)
    }
}
