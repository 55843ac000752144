//! Episodes as MCAP files: frames per view with calibration, proprio, actions, task, seed, success.
//!
//! Layout (one file per episode):
//! * `/frames` — wire frames, exactly as the camera publishes them ([`FrameHeader`] bytes, then the
//!   payload), so replay is bit-exact; log time = simulated time;
//! * `/actions` — the `f32` action applied after each frame (one fewer than frames: the last frame
//!   shows the outcome);
//! * Foxglove's view of the same data ([`r3dp_recording::foxglove`]), so a recorded episode opens in
//!   Foxglove without conversion: `/camera/<view>/image` (`foxglove.CompressedImage`, PNG),
//!   `/camera/<view>/calibration` (`foxglove.CameraCalibration`, K), `/camera/<view>/depth`
//!   (`foxglove.RawImage`, `16UC1` in the `/depth` unit), `/foxglove/proprio` and
//!   `/foxglove/actions` (`r3dp.Vector` JSON: plottable values);
//! * `/depth` — per frame, camera-frame depth of every view, `u16` little-endian `[V, H, W]` in units of
//!   0.1 mm (0 = nothing hit); geometry supervision for the teacher VGGT (#15);
//! * `/ids` — per frame, the object-id mask `u8` `[V, H, W]` (see [`crate::render::ids`]);
//! * metadata record `r3dp.episode` — task, seed, success, steps, resolution, views, control period,
//!   whether the light was varied, and the expert's perturbation ([`ActionNoise`]) if any.

use crate::world::{ACTION_PER_ARM, World};
use crate::{ACTION_DIM, Env, EnvConfig, Error, Expert, PROPRIO_DIM, Task};
use r3dp_recording::{Recording, Schema, WIRE_ENCODING, Writer, foxglove};
use r3dp_schemas::{FrameHeader, Recorded, WireHeader};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::Path;

const FRAMES: &str = "/frames";
const ACTIONS: &str = "/actions";
const DEPTH: &str = "/depth";
const IDS: &str = "/ids";
/// Depth unit of `/depth`: 0.1 mm, so `u16` covers 6.5 m at a quantisation far below the teacher's error.
pub const DEPTH_UNIT_M: f32 = 1e-4;
const META: &str = "r3dp.episode";
const FORMAT: &str = "1";

const FRAME_LAYOUT: &str = "r3dp.FrameHeader.v2 (880 bytes, #[repr(C)], little-endian; see \
schemas/src/frame.rs) followed by its payload: num_views planar RGB8 images [3,H,W], zero padding \
to 8 bytes, proprio_len f32";
const DEPTH_LAYOUT: &str = "u16 little-endian [num_views, H, W]: camera-frame depth in units of 0.1 mm \
(0 = nothing hit, or farther than 6.5535 m)";
const IDS_LAYOUT: &str = "u8 [num_views, H, W]: object ids (0 background, 1 table, 10+i pad i, 20+i block \
i, 30+arm gripper)";
const ACTION_LAYOUT: &str = "f32 little-endian [10]: left x, y, z, yaw, grip; right x, y, z, yaw, grip \
(grip >= 0.5 opens)";

/// What an episode was.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    pub task: Task,
    pub seed: u64,
    pub success: bool,
    /// Actions applied.
    pub steps: u32,
    pub width: u32,
    pub height: u32,
    pub views: Vec<String>,
    pub control_dt: f32,
    /// Whether the light direction was drawn from the seed ([`crate::EnvConfig::vary_light`]).
    pub vary_light: bool,
    /// How the executed actions were perturbed away from the recorded ones (`None`: not at all).
    pub action_noise: Option<ActionNoise>,
}

/// DART-style perturbation of the expert while recording (Laskey et al. 2017, "DART: Noise
/// Injection for Robust Imitation Learning"): on a random share of the steps the simulator executes
/// the expert's command with its position moved in x and y, while `/actions` keeps the expert's own
/// command. The next steps' labels are then the closed-loop expert's corrections from where the
/// perturbation left the arm — states a cloned policy reaches by its own errors and a clean
/// demonstration never shows: an approach beside the block, a grasp off the block's centre (which
/// the expert compensates when it places), a missed grasp and its retry.
///
/// An arm is never perturbed while its gripper opens from closed (a release): a block let go at an
/// offset cannot be corrected, and the demonstration must still succeed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionNoise {
    /// Half-width of the uniform x and y offsets, m (private: [`ActionNoise::new`] checks it).
    amplitude: f32,
    /// Chance that a step's command (each arm drawn on its own) is perturbed.
    probability: f32,
}

impl ActionNoise {
    /// Checks the ranges: amplitude 0–0.1 m, probability 0–1.
    pub fn new(amplitude: f32, probability: f32) -> Result<Self, Error> {
        let check = |what: &str, v: f32, hi: f32, unit: &str| {
            if (0.0..=hi).contains(&v) {
                Ok(())
            } else {
                Err(Error::Mismatch {
                    what: format!("action noise {what}"),
                    got: format!("{v}{unit}"),
                    expected: format!("0–{hi}{unit}"),
                })
            }
        };
        check("amplitude", amplitude, 0.1, " m")?;
        check("probability", probability, 1.0, "")?;
        Ok(Self {
            amplitude,
            probability,
        })
    }

    /// The perturbation of the episode of `seed` (a fixed stream, so a recording is reproducible).
    pub fn perturber(self, seed: u64) -> Perturber {
        Perturber {
            noise: self,
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x4441_5254_6e6f_6973),
        }
    }

    fn to_meta(self) -> String {
        format!("{} {}", self.amplitude, self.probability)
    }

    /// Parses [`ActionNoise::to_meta`]'s form; `Err` says what is wrong with it.
    fn from_meta(v: &str) -> Result<Self, String> {
        let parsed = v
            .split_once(' ')
            .and_then(|(a, p)| Some((a.parse().ok()?, p.parse().ok()?)));
        let (a, p) =
            parsed.ok_or_else(|| format!("{v:?} is not \"<amplitude m> <probability>\""))?;
        Self::new(a, p).map_err(|e| e.to_string())
    }
}

/// A recorded episode, read back.
#[derive(Debug, Clone)]
pub struct Episode {
    pub meta: EpisodeMeta,
    /// Wire frames with their log times (ns of simulated time).
    pub frames: Vec<(u64, FrameHeader, Vec<u8>)>,
    pub actions: Vec<[f32; ACTION_DIM]>,
    /// Per frame, `[V, H, W]` depth in [`DEPTH_UNIT_M`] (empty for episodes recorded before #15).
    pub depth: Vec<Vec<u16>>,
    /// Per frame, `[V, H, W]` object ids (empty for episodes recorded before #15).
    pub ids: Vec<Vec<u8>>,
}

/// Quantises metres to the `/depth` unit; misses and anything beyond the range become 0 (invalid).
pub fn quantize_depth(m: f32) -> u16 {
    let q = (m / DEPTH_UNIT_M).round();
    if m > 0.0 && q.is_finite() && q <= f32::from(u16::MAX) {
        q as u16
    } else {
        0
    }
}

/// One episode's [`ActionNoise`], step by step.
#[derive(Debug, Clone)]
pub struct Perturber {
    noise: ActionNoise,
    rng: ChaCha8Rng,
}

impl Perturber {
    /// The action to execute for the expert's `label` in `w` (call once per step, in order).
    pub fn apply(&mut self, label: &[f32; ACTION_DIM], w: &World) -> [f32; ACTION_DIM] {
        let mut a = *label;
        for (arm, g) in w.grippers.iter().enumerate() {
            // Draw every step, perturbed or not, so one step's choice does not shift the rest.
            let hit = self.rng.random::<f32>() < self.noise.probability;
            let dx = self.rng.random_range(-1.0f32..=1.0) * self.noise.amplitude;
            let dy = self.rng.random_range(-1.0f32..=1.0) * self.noise.amplitude;
            let c = &mut a[arm * ACTION_PER_ARM..(arm + 1) * ACTION_PER_ARM];
            let releasing = c[4] >= 0.5 && !g.is_open();
            if hit && !releasing {
                c[0] += dx;
                c[1] += dy;
            }
        }
        a
    }
}

/// Runs the scripted expert on `task`/`seed` and records the episode to `path` (atomically).
/// With `noise` the executed actions are perturbed ([`ActionNoise`]); `/actions` holds the expert's.
/// `on_step` is called after every step (for a progress bar).
pub fn record(
    task: Task,
    seed: u64,
    config: EnvConfig,
    noise: Option<ActionNoise>,
    path: &Path,
    mut on_step: impl FnMut(),
) -> Result<EpisodeMeta, Error> {
    let mut env = Env::new(task, seed, config)?;
    let mut expert = Expert::new(task, &env.world);
    let mut perturber = noise.map(|n| n.perturber(seed));
    let mut w = Writer::create(path)?;
    let frames = w.channel(
        FRAMES,
        Schema::wire(FrameHeader::wire_type_name(), FRAME_LAYOUT),
        WIRE_ENCODING,
        &BTreeMap::new(),
    )?;
    let actions = w.channel(
        ACTIONS,
        Schema::wire("r3dp.Action.v1", ACTION_LAYOUT),
        "r3dp-f32le",
        &BTreeMap::new(),
    )?;
    let names: Vec<String> = env.cameras.iter().map(|c| c.name.clone()).collect();
    let fox = foxglove::Channels::add(&mut w, &names, true)?;
    let dt_ns = (f64::from(config.control_dt) * 1e9).round() as u64;
    let depth = w.channel(
        DEPTH,
        Schema::wire("r3dp.Depth.v1", DEPTH_LAYOUT),
        "r3dp-u16le",
        &BTreeMap::new(),
    )?;
    let ids = w.channel(
        IDS,
        Schema::wire("r3dp.ObjectIds.v1", IDS_LAYOUT),
        "r3dp-u8",
        &BTreeMap::new(),
    )?;
    let mut success = env.success();
    let mut id = 0u64;
    loop {
        let t = id * dt_ns;
        let h = env.frame_header(id, t);
        let views = env.render();
        let mut msg = bytemuck::bytes_of(&h).to_vec();
        let n = msg.len();
        msg.resize(n + h.payload_bytes()?, 0);
        env.write_payload(&h, &views, &mut msg[n..]);
        w.write(frames, t, &msg)?;
        let px = h.pixel_bytes();
        let proprio: Vec<f32> = msg[n + h.proprio_offset()..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let nv = h.num_views as usize;
        fox.write_frame(
            &mut w,
            t,
            h.t_capture_ns,
            id,
            h.width,
            h.height,
            &msg[n..n + px],
            &h.intrinsics[..nv],
            &proprio,
        )?;
        let d: Vec<u8> = views
            .iter()
            .flat_map(|v| {
                v.depth
                    .iter()
                    .flat_map(|&m| quantize_depth(m).to_le_bytes())
            })
            .collect();
        w.write(depth, t, &d)?;
        fox.write_depth(&mut w, t, h.width, h.height, &d)?;
        let m: Vec<u8> = views.iter().flat_map(|v| v.ids.iter().copied()).collect();
        w.write(ids, t, &m)?;
        if success || env.timed_out() {
            break;
        }
        let a = expert.act(&env.world);
        w.write(actions, t, bytemuck::cast_slice(&a))?;
        fox.write_actions(&mut w, t, t, id, ACTION_DIM, &a)?;
        match &mut perturber {
            Some(p) => env.step(&p.apply(&a, &env.world))?,
            None => env.step(&a)?,
        }
        success = env.success();
        id += 1;
        on_step();
    }
    let meta = EpisodeMeta {
        task,
        seed,
        success,
        steps: env.steps,
        width: config.width,
        height: config.height,
        views: env.cameras.iter().map(|c| c.name.clone()).collect(),
        control_dt: config.control_dt,
        vary_light: config.vary_light,
        action_noise: noise,
    };
    w.metadata(META, meta.to_map())?;
    w.finish()?;
    Ok(meta)
}

impl EpisodeMeta {
    fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::from([
            ("format".into(), FORMAT.into()),
            ("task".into(), self.task.name().into()),
            ("seed".into(), self.seed.to_string()),
            ("success".into(), self.success.to_string()),
            ("steps".into(), self.steps.to_string()),
            ("width".into(), self.width.to_string()),
            ("height".into(), self.height.to_string()),
            ("views".into(), self.views.join(",")),
            ("control_dt".into(), self.control_dt.to_string()),
            ("action_dim".into(), ACTION_DIM.to_string()),
            ("proprio_dim".into(), PROPRIO_DIM.to_string()),
            ("vary_light".into(), self.vary_light.to_string()),
        ]);
        if let Some(n) = &self.action_noise {
            m.insert("action_noise".into(), n.to_meta());
        }
        m
    }

    fn from_map(path: &Path, m: &BTreeMap<String, String>) -> Result<Self, Error> {
        let bad = |why: String| Error::NotAnEpisode {
            path: path.to_owned(),
            why,
        };
        let get = |k: &str| {
            m.get(k)
                .ok_or_else(|| bad(format!("metadata {META:?} has no {k:?}")))
        };
        fn num<T: std::str::FromStr>(
            v: &str,
            k: &str,
            bad: &dyn Fn(String) -> Error,
        ) -> Result<T, Error> {
            v.parse()
                .map_err(|_| bad(format!("metadata {k:?} = {v:?} is not a number")))
        }
        if get("format")? != FORMAT {
            return Err(bad(format!(
                "episode format {:?}, this build reads {FORMAT:?}",
                get("format")?
            )));
        }
        Ok(Self {
            task: Task::parse(get("task")?)?,
            seed: num(get("seed")?, "seed", &bad)?,
            success: get("success")? == "true",
            steps: num(get("steps")?, "steps", &bad)?,
            width: num(get("width")?, "width", &bad)?,
            height: num(get("height")?, "height", &bad)?,
            views: get("views")?.split(',').map(str::to_owned).collect(),
            control_dt: num(get("control_dt")?, "control_dt", &bad)?,
            // Absent in episodes recorded before #15, which all used the fixed light.
            vary_light: m.get("vary_light").is_some_and(|v| v == "true"),
            action_noise: match m.get("action_noise") {
                None => None,
                Some(v) => Some(
                    ActionNoise::from_meta(v)
                        .map_err(|why| bad(format!("metadata \"action_noise\": {why}")))?,
                ),
            },
        })
    }
}

/// Splits a recorded wire frame into its header and payload, checking both.
pub fn decode_frame(
    path: &Path,
    index: usize,
    data: &[u8],
) -> Result<(FrameHeader, Vec<u8>), Error> {
    let (h, n) = FrameHeader::from_recorded(data).map_err(|e| Error::NotAnEpisode {
        path: path.to_owned(),
        why: format!("frame message {index}: {e}"),
    })?;
    h.validate_with_payload(data.len() - n)
        .map_err(|e| Error::NotAnEpisode {
            path: path.to_owned(),
            why: format!("frame message {index}: {e}"),
        })?;
    Ok((h, data[n..].to_vec()))
}

/// The metadata of an episode file (`rec` read from `path`): its task, seed, size, ….
pub fn meta_of(path: &Path, rec: &Recording) -> Result<EpisodeMeta, Error> {
    let m = rec.metadata.get(META).ok_or_else(|| Error::NotAnEpisode {
        path: path.to_owned(),
        why: format!("no {META:?} metadata record"),
    })?;
    EpisodeMeta::from_map(path, m)
}

/// Whether a recording is an episode file (`r3dp record`: one episode, frame ids from 0) rather than
/// a session (`r3dp up --record`, whose frames carry the live camera's episode counters).
pub fn is_episode(rec: &Recording) -> bool {
    rec.metadata.contains_key(META)
}

impl Episode {
    /// Reads and checks an episode file.
    pub fn read(path: &Path) -> Result<Self, Error> {
        Self::from_recording(path, Recording::read(path)?)
    }

    /// Parses and checks an episode file's bytes (`path` names it in errors).
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Self, Error> {
        Self::from_recording(path, Recording::parse(path, bytes)?)
    }

    fn from_recording(path: &Path, rec: Recording) -> Result<Self, Error> {
        let bad = |why: String| Error::NotAnEpisode {
            path: path.to_owned(),
            why,
        };
        let meta = rec
            .metadata
            .get(META)
            .ok_or_else(|| bad(format!("no {META:?} metadata record")))?;
        let meta = EpisodeMeta::from_map(path, meta)?;
        let mut frames = Vec::new();
        for (i, m) in rec.on(FRAMES).enumerate() {
            let (h, payload) = decode_frame(path, i, &m.data)?;
            if h.frame_id != i as u64
                || h.num_views as usize != meta.views.len()
                || h.width != meta.width
                || h.height != meta.height
            {
                return Err(bad(format!(
                    "frame message {i} is frame {} with {} views of {}×{}; the episode has \
                     consecutive frames with {} views of {}×{}",
                    h.frame_id,
                    h.num_views,
                    h.width,
                    h.height,
                    meta.views.len(),
                    meta.width,
                    meta.height
                )));
            }
            frames.push((m.log_time, h, payload));
        }
        let mut actions = Vec::new();
        for (i, m) in rec.on(ACTIONS).enumerate() {
            let a: [f32; ACTION_DIM] = bytemuck::try_pod_read_unaligned(&m.data).map_err(|_| {
                bad(format!(
                    "action message {i} has {} bytes, expected {}",
                    m.data.len(),
                    4 * ACTION_DIM
                ))
            })?;
            actions.push(a);
        }
        let plane = meta.views.len() * meta.width as usize * meta.height as usize;
        let mut depth = Vec::new();
        for (i, m) in rec.on(DEPTH).enumerate() {
            if m.data.len() != 2 * plane {
                return Err(bad(format!(
                    "depth message {i} has {} bytes, expected {} (u16 [{}, {}, {}])",
                    m.data.len(),
                    2 * plane,
                    meta.views.len(),
                    meta.height,
                    meta.width
                )));
            }
            depth.push(
                m.data
                    .chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect(),
            );
        }
        let mut ids = Vec::new();
        for (i, m) in rec.on(IDS).enumerate() {
            if m.data.len() != plane {
                return Err(bad(format!(
                    "id-mask message {i} has {} bytes, expected {plane}",
                    m.data.len()
                )));
            }
            ids.push(m.data.to_vec());
        }
        if (!depth.is_empty() && depth.len() != frames.len())
            || (!ids.is_empty() && ids.len() != frames.len())
        {
            return Err(bad(format!(
                "{} frames but {} depth and {} id-mask messages; expected one of each per frame",
                frames.len(),
                depth.len(),
                ids.len()
            )));
        }
        if frames.is_empty() || actions.len() + 1 != frames.len() {
            return Err(bad(format!(
                "{} frames and {} actions; expected one action per frame but the last",
                frames.len(),
                actions.len()
            )));
        }
        Ok(Self {
            meta,
            frames,
            actions,
            depth,
            ids,
        })
    }
}
