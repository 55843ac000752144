//! The AFSC core's late-rebase choice, measured (`r3dp_models::afsc::Rebase`). When the S3DF of key
//! observation `k` reaches the realtime fast encoder only at observation `j = k + d`, the core can
//! replay the chain from it over the images it kept (`d + 1` TFPNet passes; the in-process chain's
//! feature by construction) or take the shortest form `G(G(S3DF_k, I_k), I_j)` (two passes, a chain
//! the policy never saw). For each delay `d`, on a shipped R3DP policy's closed-loop episodes in
//! process (its teacher and TFPNet; the observations it made), this reports each form's per-token
//! cosine to the in-process chain at the arrival and the observations after it, what realtime serves
//! before the arrival (`G(F̂_prev, I)`), and the arrival's wall time (HDR p50/p99).

use anyhow::{Context, Result};
use candle_core::Tensor;
use r3dp_models::afsc::{self, Afsc, Made, Obs, Rebase};
use r3dp_sim::{ACTION_DIM, Env, EnvConfig, Task};
use r3dp_telemetry::{Histograms, write_atomic};
use r3dp_train::features::{FeatureSource, full_images};
use r3dp_train::policy::{Observation, PolicyNet, cameras, downsample};
use r3dp_train::tfpnet::cosine;
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// The R3DP policy whose closed-loop episodes give the observations; its teacher and TFPNet
    /// are the slow and fast systems.
    #[arg(long, default_value = "checkpoints/policy-r3dp-pick-place.safetensors")]
    checkpoint: PathBuf,
    /// pick-place, stack-blocks or handover.
    #[arg(long, default_value = "pick-place", value_parser = |s: &str| Task::parse(s).map_err(|e| e.to_string()))]
    task: Task,
    /// Episodes, seeds `seed_start …` (the policies trained on 0–99).
    #[arg(long, default_value_t = 8)]
    episodes: u64,
    #[arg(long, default_value_t = 917_000)]
    seed_start: u64,
    /// Steps of each chunk executed before the next observation.
    #[arg(long, default_value_t = 4)]
    action_steps: usize,
    /// Observations per key frame.
    #[arg(long, default_value_t = 8)]
    tau: u64,
    /// Observations per episode at most.
    #[arg(long, default_value_t = 24)]
    observations: usize,
    /// S3DF delays to measure, in observations.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    delays: Vec<u64>,
    /// Write `afsc.md` here.
    #[arg(long)]
    out: Option<PathBuf>,
}

/// One closed-loop episode of the policy in process at `tau` (as `r3dp eval policy --tau` runs it):
/// the full-resolution images `(V, 3, H, W)` of its first `n` observations and the feature each was
/// served, the in-process chain (every S3DF on time).
fn observe_policy(
    net: &PolicyNet,
    source: &FeatureSource,
    (task, seed, tau): (Task, u64, u64),
    action_steps: usize,
    n: usize,
) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
    let (cw, ch) = net.info.camera_size;
    let config = EnvConfig {
        width: cw as u32,
        height: ch as u32,
        ..EnvConfig::default()
    };
    let mut env = Env::new(task, seed, config)?;
    let mut online = source.online(Some(tau))?;
    let (mut out, mut served) = (Vec::new(), Vec::new());
    'run: while out.len() < n && !env.success() && !env.timed_out() {
        let views = env.render();
        let hdr = env.frame_header(out.len() as u64, 0);
        let v = views.len();
        let rgb: Vec<u8> = views.iter().flat_map(|x| x.rgb.iter().copied()).collect();
        let images = full_images(&rgb, v, ch, cw)?;
        let obs = Observation {
            image: downsample(&rgb, v, ch, cw, net.info.model.image_scale).0,
            proprio: env.world.proprio().to_vec(),
            cameras: cameras(&hdr),
        };
        let feat = online.next(&images)?;
        let noise = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ out.len() as u64;
        out.push(images);
        let chunk = net.act(&obs, Some(&feat), noise)?;
        served.push(feat);
        for a in chunk.chunks_exact(ACTION_DIM).take(action_steps) {
            env.step(a)?;
            if env.success() || env.timed_out() {
                break 'run;
            }
        }
    }
    Ok((out, served))
}

fn mean_cos(a: &Tensor, b: &Tensor) -> Result<f64> {
    Ok(f64::from(cosine(a, b)?.mean_all()?.to_scalar::<f32>()?))
}

/// Running mean and minimum.
#[derive(Default, Clone, Copy)]
struct Stat {
    sum: f64,
    n: u64,
    min: f64,
}

impl Stat {
    fn add(&mut self, x: f64) {
        self.min = if self.n == 0 { x } else { self.min.min(x) };
        self.sum += x;
        self.n += 1;
    }
    fn show(&self) -> String {
        if self.n == 0 {
            return "—".into();
        }
        format!("{:.4} (min {:.4})", self.sum / self.n as f64, self.min)
    }
}

pub fn run(a: Args) -> Result<()> {
    anyhow::ensure!(a.tau >= 1, "--tau must be at least 1");
    anyhow::ensure!(
        (1..=8).contains(&a.action_steps),
        "--action-steps must be 1 to 8"
    );
    let policy = PolicyNet::load(&a.checkpoint)
        .with_context(|| format!("the policy {}", a.checkpoint.display()))?;
    let source = FeatureSource::for_variant(policy.info.variant, &policy.info.features)?;
    let Some(FeatureSource::Chained {
        teacher, tfpnet, ..
    }) = &source
    else {
        anyhow::bail!(
            "{} is a {} policy: AFSC needs an r3dp one (teacher and TFPNet)",
            a.checkpoint.display(),
            policy.info.variant.name()
        );
    };
    let g = afsc::Fast::Tfpnet(tfpnet);
    let zero = Tensor::zeros(1, candle_core::DType::F32, &candle_core::Device::Cpu)?;
    // Per delay, per form: cosine at the arrival, after it (to the next key frame), before it.
    let forms = [Rebase::Replay, Rebase::Shortest];
    let mut at = vec![[Stat::default(); 2]; a.delays.len()];
    let mut after = vec![[Stat::default(); 2]; a.delays.len()];
    let mut before = vec![Stat::default(); a.delays.len()];
    let mut hist = Histograms::new();
    for seed in a.seed_start..a.seed_start + a.episodes {
        let (images, trained) = observe_policy(
            &policy,
            source.as_ref().expect("checked above"),
            (a.task, seed, a.tau),
            a.action_steps,
            a.observations,
        )?;
        // Each key observation's S3DF (the roll-out's teacher passes, again: `Online` keeps none).
        let s3df: Vec<Option<Tensor>> = (0..images.len())
            .map(|j| {
                afsc::Schedule::every(a.tau)
                    .is_key(j as u64)
                    .then(|| teacher.s3df(&images[j]))
                    .transpose()
            })
            .collect::<r3dp_train::Result<_>>()?;
        for (di, &d) in a.delays.iter().enumerate() {
            for (fi, &rebase) in forms.iter().enumerate() {
                let cfg = afsc::Config {
                    rebase,
                    ..afsc::Config::deploy(a.tau, d.max(8))
                };
                let mut core = Afsc::new(cfg, zero.clone());
                // The episode start waits for its S3DF (the realtime start rule): on time.
                let mut since_arrival = false;
                for (j, img) in images.iter().enumerate() {
                    let o = Obs {
                        id: j as u64,
                        episode_start: 0,
                    };
                    let due = if j == 0 {
                        Some(0)
                    } else {
                        j.checked_sub(d as usize)
                    };
                    if let Some(k) = due.filter(|&k| s3df[k].is_some()) {
                        core.s3df(k as u64, s3df[k].clone().expect("a key frame's S3DF"));
                    }
                    let t0 = Instant::now();
                    let r = core.observe(o, img.clone(), &g)?;
                    let dt = t0.elapsed();
                    let c = mean_cos(&r.feature, &trained[j])?;
                    let pos = j as u64 % a.tau;
                    if pos == 0 {
                        since_arrival = false;
                    }
                    match r.made {
                        Made::Late { .. } => {
                            at[di][fi].add(c);
                            hist.record(&format!("d={d} {rebase:?} arrival"), dt);
                            since_arrival = true;
                        }
                        Made::Chained if since_arrival => after[di][fi].add(c),
                        // A later key frame and the observations until its S3DF arrives.
                        Made::Chained if fi == 0 && j as u64 >= a.tau && pos < d => {
                            before[di].add(c)
                        }
                        _ => {}
                    }
                }
            }
        }
    }
    let mut report = format!(
        "# AFSC: replay or shortest rebase of a late S3DF\n\n`cargo run --release -p r3dp-perf -- afsc \
         --checkpoint {} --task {} --episodes {} --seed-start {} --action-steps {} --tau {} --observations {} --delays {}` \
         (the policy's closed-loop episodes in process; per-token cosine to the in-process chain, mean and minimum)\n\n\
         | delay d | served before the S3DF arrives, G(F̂_prev, I) | at arrival: replay | at arrival: shortest | after arrival: replay | after arrival: shortest | arrival wall time replay p50 / p99 | shortest p50 / p99 |\n\
         |---|---|---|---|---|---|---|---|\n",
        a.checkpoint.display(),
        a.task,
        a.episodes,
        a.seed_start,
        a.action_steps,
        a.tau,
        a.observations,
        a.delays
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(","),
    );
    let ms = |name: &str, q: f64| {
        hist.get(name).map_or("—".into(), |h| {
            format!("{:.1}", h.value_at_quantile(q) as f64 / 1e6)
        })
    };
    for (di, &d) in a.delays.iter().enumerate() {
        let (r, s) = (
            format!("d={d} Replay arrival"),
            format!("d={d} Shortest arrival"),
        );
        report += &format!(
            "| {d} | {} | {} | {} | {} | {} | {} / {} ms | {} / {} ms |\n",
            before[di].show(),
            at[di][0].show(),
            at[di][1].show(),
            after[di][0].show(),
            after[di][1].show(),
            ms(&r, 0.5),
            ms(&r, 0.99),
            ms(&s, 0.5),
            ms(&s, 0.99),
        );
    }
    println!("{report}");
    if let Some(dir) = &a.out {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        write_atomic(&dir.join("afsc.md"), report.as_bytes())?;
    }
    Ok(())
}
