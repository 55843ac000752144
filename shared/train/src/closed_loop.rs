//! Closed-loop evaluation of a trained policy in the built-in simulator, in process: the simulator
//! steps as the policy acts, each inference's chunk of 8 actions executed before the next
//! observation (DP's `n_action_steps`; fewer with `action_steps`), until the task's own success
//! rule holds or its step limit is used up. Deterministic for a seed: the spawn, the frozen networks and the DDIM noise (seeded by
//! episode seed and inference index) are all fixed, so the same command gives the same table.
//!
//! The output follows LeRobot's `eval_info.json` (per-episode seed, success, steps, reward; the
//! aggregate success rate), with a Wilson 95 % interval on the rate; the first episodes can be
//! written as an animated GIF (both cameras side by side).

use crate::features::{FeatureSource, full_images};
use crate::policy::{Observation, PolicyNet, cameras, downsample};
use crate::{Error, Result, write_atomic};
use r3dp_models::policy::N_ACTION_STEPS;
use r3dp_sim::{ACTION_DIM, Env, EnvConfig, Task};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    pub task: Task,
    pub episodes: usize,
    /// Episode seeds are `seed_start … seed_start + episodes − 1`.
    pub seed_start: u64,
    /// Policy inferences per key frame (`r3dp`); `None`: the τ it was trained with.
    pub tau: Option<u64>,
    /// Steps of each chunk executed before the next observation (1 ..= 8); `None`: all 8, as the
    /// policies are trained (Diffusion Policy's `n_action_steps`). Fewer re-observe sooner, at the
    /// cost of more inferences; an evaluation-time choice only (the network is the same).
    pub action_steps: Option<usize>,
    /// Write the first `gif_episodes` episodes to this GIF.
    pub gif: Option<PathBuf>,
    pub gif_episodes: usize,
}

/// One episode, as LeRobot's `per_episode` rows (plus ours).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeResult {
    pub episode_ix: usize,
    pub seed: u64,
    pub success: bool,
    /// Control steps taken (the task's limit when it failed by timing out).
    pub steps: u32,
    /// The simulator has no shaped reward: 1 on success, 0 otherwise.
    pub sum_reward: f64,
    pub max_reward: f64,
    pub inferences: u64,
    /// Observations that ran the teacher (every one for `dp-vggt*`, one in τ for `r3dp`).
    pub key_frames: u64,
    /// The control step after which a gripper first held the task's carried block (`None`: never;
    /// in stack-blocks a grasp of the red base block does not count), which separates failures to
    /// grasp from failures to place.
    pub first_grasp_step: Option<u32>,
    /// The closest (m, horizontally) the carried block came to rest to its target's centre, after
    /// any control step ([`Task::placement_offset`]; `None`: it never lay still on it). In
    /// stack-blocks it tells a near miss of the 1.5 cm rule from a block never put down on the
    /// red one; for the pad tasks it also counts the table beside the pad, so it starts at the
    /// block's distance from the pad.
    pub closest_placement_m: Option<f32>,
}

/// The aggregate, LeRobot's `aggregated` (plus the interval).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Aggregate {
    pub n_episodes: usize,
    pub n_success: usize,
    pub pc_success: f64,
    /// Wilson score interval at 95 %, in percent.
    pub pc_success_ci95: (f64, f64),
    pub avg_sum_reward: f64,
    pub avg_max_reward: f64,
    /// Mean steps of the successful episodes.
    pub avg_success_steps: Option<f64>,
    /// Episodes in which the carried block was grasped, in percent.
    pub pc_grasped: f64,
    pub eval_s: f64,
    pub eval_ep_s: f64,
}

/// `eval_info.json`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct EvalInfo {
    pub policy: PathBuf,
    pub variant: String,
    pub task: Task,
    pub policy_step: u64,
    pub tau: Option<u64>,
    /// Steps of each chunk executed per inference.
    pub action_steps: usize,
    pub seed_start: u64,
    pub per_episode: Vec<EpisodeResult>,
    pub aggregated: Aggregate,
    pub video_paths: Vec<PathBuf>,
}

pub use r3dp_telemetry::episodes::wilson;

/// Refuses evaluation seeds that the policy was trained on, and another task.
pub fn check_seeds(net: &PolicyNet, opts: &EvalOptions) -> Result<()> {
    let info = &net.info;
    if info.task != opts.task {
        return Err(Error::Invalid(format!(
            "the policy was trained on {}, not {}: evaluate it on its own task",
            info.task, opts.task
        )));
    }
    let range = opts.seed_start..opts.seed_start.saturating_add(opts.episodes as u64);
    let overlap: Vec<u64> = info
        .train_seeds
        .iter()
        .copied()
        .filter(|s| range.contains(s))
        .collect();
    if !overlap.is_empty() {
        let max = info.train_seeds.iter().max().copied().unwrap_or(0);
        return Err(Error::Invalid(format!(
            "evaluation seeds {}..{} overlap {} of the policy's training episodes (seeds {}{}); \
             evaluate on held-out seeds, e.g. --seed-start {}",
            range.start,
            range.end,
            overlap.len(),
            overlap
                .iter()
                .take(5)
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", "),
            if overlap.len() > 5 { ", …" } else { "" },
            max + 1
        )));
    }
    Ok(())
}

/// Both views side by side, interleaved RGB `(V·W) × H`, for the GIF.
fn side_by_side(views: &[r3dp_sim::View]) -> (Vec<u8>, u16, u16) {
    let (w, h) = (views[0].width as usize, views[0].height as usize);
    let total_w = w * views.len();
    let mut out = vec![0u8; total_w * h * 3];
    for (v, view) in views.iter().enumerate() {
        for y in 0..h {
            for x in 0..w {
                for c in 0..3 {
                    out[(y * total_w + v * w + x) * 3 + c] = view.rgb[c * w * h + y * w + x];
                }
            }
        }
    }
    (out, total_w as u16, h as u16)
}

/// How each episode runs the policy: τ (R3DP's inferences per key frame) and the chunk steps
/// executed per inference, both resolved from [`EvalOptions`].
#[derive(Clone, Copy)]
struct Deploy {
    tau: Option<u64>,
    action_steps: usize,
}

/// Runs one episode; `frames` collects GIF frames (every second step) when given.
fn episode(
    net: &PolicyNet,
    source: Option<&FeatureSource>,
    Deploy { tau, action_steps }: Deploy,
    task: Task,
    seed: u64,
    ix: usize,
    mut frames: Option<&mut Vec<(Vec<u8>, u16, u16)>>,
) -> Result<EpisodeResult> {
    let (cw, ch) = net.info.camera_size;
    let config = EnvConfig {
        width: cw as u32,
        height: ch as u32,
        ..EnvConfig::default()
    };
    let mut env = Env::new(task, seed, config)?;
    let mut online = source.map(|s| s.online(tau)).transpose()?;
    let scale = net.info.model.image_scale;
    let mut inferences = 0u64;
    let mut first_grasp_step = None;
    let mut closest_placement_m: Option<f32> = None;
    let carried = task.carried_block();
    let success = 'run: loop {
        if env.success() {
            break true;
        }
        if env.timed_out() {
            break false;
        }
        let views = env.render();
        if let Some(f) = frames.as_deref_mut() {
            f.push(side_by_side(&views));
        }
        let hdr = env.frame_header(inferences, 0);
        let v = views.len();
        let rgb: Vec<u8> = views.iter().flat_map(|x| x.rgb.iter().copied()).collect();
        let obs = Observation {
            image: downsample(&rgb, v, ch, cw, scale).0,
            proprio: env.world.proprio().to_vec(),
            cameras: cameras(&hdr),
        };
        let feat = match online.as_mut() {
            Some(o) => Some(o.next(&full_images(&rgb, v, ch, cw)?)?),
            None => None,
        };
        let noise = r3dp_models::policy::noise_seed(seed, inferences);
        let chunk = net.act(&obs, feat.as_ref(), noise)?;
        inferences += 1;
        for (k, a) in chunk
            .chunks_exact(ACTION_DIM)
            .take(action_steps)
            .enumerate()
        {
            env.step(a)?;
            if first_grasp_step.is_none() && !env.world.grasp_history[carried].is_empty() {
                first_grasp_step = Some(env.steps);
            }
            if let Some(d) = task.placement_offset(&env.world) {
                closest_placement_m = Some(closest_placement_m.map_or(d, |c| c.min(d)));
            }
            if env.success() {
                break 'run true;
            }
            if env.timed_out() {
                break 'run false;
            }
            if k % 2 == 1
                && k + 1 < action_steps
                && let Some(f) = frames.as_deref_mut()
            {
                f.push(side_by_side(&env.render()));
            }
        }
    };
    if let Some(f) = frames {
        f.push(side_by_side(&env.render()));
    }
    let r = if success { 1.0 } else { 0.0 };
    Ok(EpisodeResult {
        episode_ix: ix,
        seed,
        success,
        steps: env.steps,
        sum_reward: r,
        max_reward: r,
        inferences,
        key_frames: online.as_ref().map_or(0, |o| o.key_frames()),
        first_grasp_step,
        closest_placement_m,
    })
}

/// Writes `frames` as a looping GIF (0.2 s per frame: every second control step of 0.1 s).
fn write_gif(path: &Path, frames: &[(Vec<u8>, u16, u16)]) -> Result<()> {
    let Some(&(_, w, h)) = frames.first().map(|(p, w, h)| (p, *w, *h)).as_ref() else {
        return Ok(());
    };
    let mut buf = Vec::new();
    {
        let gif_err = |e: gif::EncodingError| Error::Invalid(format!("{}: {e}", path.display()));
        let mut enc = gif::Encoder::new(&mut buf, w, h, &[]).map_err(gif_err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
        for (px, fw, fh) in frames {
            let mut f = gif::Frame::from_rgb_speed(*fw, *fh, px, 10);
            f.delay = 20;
            enc.write_frame(&f).map_err(gif_err)?;
        }
    }
    write_atomic(path, &buf)
}

/// Evaluates the policy at `weights` (loaded as `net`) in closed loop; `on_episode(done, total,
/// result)` reports progress.
pub fn evaluate(
    weights: &Path,
    net: &PolicyNet,
    opts: &EvalOptions,
    on_episode: &mut dyn FnMut(usize, usize, &EpisodeResult),
) -> Result<EvalInfo> {
    check_seeds(net, opts)?;
    if opts.episodes == 0 {
        return Err(Error::Invalid("--episodes must be at least 1".into()));
    }
    if opts.tau == Some(0) {
        return Err(Error::Invalid("--tau must be at least 1".into()));
    }
    let action_steps = opts.action_steps.unwrap_or(N_ACTION_STEPS);
    if !(1..=N_ACTION_STEPS).contains(&action_steps) {
        return Err(Error::Invalid(format!(
            "--action-steps {action_steps}: expected 1 to {N_ACTION_STEPS} (the chunk's length)"
        )));
    }
    let source = FeatureSource::for_variant(net.info.variant, &net.info.features)?;
    let tau = match &source {
        Some(FeatureSource::Chained { tau, .. }) => Some(opts.tau.unwrap_or(*tau)),
        _ => None,
    };
    let t0 = Instant::now();
    let mut per_episode = Vec::with_capacity(opts.episodes);
    let mut frames = Vec::new();
    for ix in 0..opts.episodes {
        let seed = opts.seed_start + ix as u64;
        let record = opts.gif.is_some() && ix < opts.gif_episodes;
        let r = episode(
            net,
            source.as_ref(),
            Deploy { tau, action_steps },
            opts.task,
            seed,
            ix,
            record.then_some(&mut frames),
        )?;
        on_episode(ix + 1, opts.episodes, &r);
        per_episode.push(r);
    }
    let mut video_paths = Vec::new();
    if let Some(g) = &opts.gif {
        write_gif(g, &frames)?;
        video_paths.push(g.clone());
    }
    let n = per_episode.len();
    let k = per_episode.iter().filter(|r| r.success).count();
    let (lo, hi) = wilson(k, n, 1.96);
    let succ: Vec<f64> = per_episode
        .iter()
        .filter(|r| r.success)
        .map(|r| f64::from(r.steps))
        .collect();
    let grasped = per_episode
        .iter()
        .filter(|r| r.first_grasp_step.is_some())
        .count();
    let eval_s = t0.elapsed().as_secs_f64();
    Ok(EvalInfo {
        policy: weights.to_owned(),
        variant: net.info.variant.name().into(),
        task: opts.task,
        policy_step: net.info.provenance.step,
        tau,
        action_steps,
        seed_start: opts.seed_start,
        aggregated: Aggregate {
            n_episodes: n,
            n_success: k,
            pc_success: 100.0 * k as f64 / n as f64,
            pc_success_ci95: (100.0 * lo, 100.0 * hi),
            avg_sum_reward: k as f64 / n as f64,
            avg_max_reward: k as f64 / n as f64,
            avg_success_steps: (!succ.is_empty())
                .then(|| succ.iter().sum::<f64>() / succ.len() as f64),
            pc_grasped: 100.0 * grasped as f64 / n as f64,
            eval_s,
            eval_ep_s: eval_s / n as f64,
        },
        per_episode,
        video_paths,
    })
}

/// The result as a Markdown table row with its header.
pub fn markdown(e: &EvalInfo) -> String {
    let a = &e.aggregated;
    let tau = e.tau.map_or("—".into(), |t| t.to_string());
    format!(
        "| policy | variant | task | τ | action steps | episodes (seeds) | success | 95 % CI | mean steps to success | grasped |\n\
         |---|---|---|---|---|---|---|---|---|---|\n\
         | {} (step {}) | {} | {} | {tau} | {} | {} ({}–{}) | **{:.0} %** ({}/{}) | {:.1}–{:.1} % | {} | {:.0} % |\n",
        e.policy.display(),
        e.policy_step,
        e.variant,
        e.task,
        e.action_steps,
        a.n_episodes,
        e.seed_start,
        e.seed_start + a.n_episodes as u64 - 1,
        a.pc_success,
        a.n_success,
        a.n_episodes,
        a.pc_success_ci95.0,
        a.pc_success_ci95.1,
        a.avg_success_steps
            .map_or("—".into(), |s| format!("{s:.1}")),
        a.pc_grasped,
    )
}
