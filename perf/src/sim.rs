//! Simulator throughput and scripted-expert success rates.
//!
//! Throughput: control steps per second of the closed loop the camera runs (physics for one 0.1 s
//! control period, then both views rendered), timed per step and split into physics and rendering,
//! from HDR histograms. Success: each task's expert on seeds `0..seeds`.

use anyhow::Result;
use r3dp_sim::{Env, EnvConfig, Expert, Task};
use r3dp_telemetry::{Histograms, render_table, write_atomic};
use std::path::PathBuf;
use std::time::Instant;

#[derive(clap::Args)]
pub struct Args {
    /// Seeds per task for the success rate.
    #[arg(long, default_value_t = 100)]
    seeds: u64,
    /// Timed steps for throughput (expert episodes back to back, pick-place).
    #[arg(long, default_value_t = 1000)]
    steps: u32,
    #[arg(long, default_value_t = 224)]
    width: u32,
    #[arg(long, default_value_t = 126)]
    height: u32,
    /// Write `sim.md` here.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(a: Args) -> Result<()> {
    let config = EnvConfig {
        width: a.width,
        height: a.height,
        ..Default::default()
    };
    let mut report = format!(
        "# Simulator\n\n`cargo run --release -p r3dp-perf -- sim --seeds {} --steps {} --width {} --height {}` \
         (one thread)\n\n",
        a.seeds, a.steps, a.width, a.height
    );
    // Throughput.
    let mut hist = Histograms::new();
    let mut env = Env::new(Task::PickPlace, 0, config)?;
    let mut expert = Expert::new(Task::PickPlace, &env.world);
    let (mut seed, start) = (0, Instant::now());
    for _ in 0..a.steps {
        if env.success() || env.timed_out() {
            seed += 1;
            env.reset(seed);
            expert = Expert::new(Task::PickPlace, &env.world);
        }
        let t0 = Instant::now();
        let act = expert.act(&env.world);
        env.step(&act)?;
        let t1 = Instant::now();
        let views = env.render();
        let t2 = Instant::now();
        std::hint::black_box(&views);
        hist.record_ns(
            "sim.physics (0.1 s, 6 substeps)",
            (t1 - t0).as_nanos() as u64,
        );
        hist.record_ns("sim.render (2 views)", (t2 - t1).as_nanos() as u64);
        hist.record_ns("sim.step (physics + render)", (t2 - t0).as_nanos() as u64);
    }
    let rate = f64::from(a.steps) / start.elapsed().as_secs_f64();
    let table = render_table(&hist.summaries());
    println!(
        "{table}\n{rate:.0} steps/s ({}×{}, 2 views)",
        a.width, a.height
    );
    report += &format!(
        "## Throughput\n\n{table}\n**{rate:.0} steps/s** at {}×{}, both views, shadows on.\n\n",
        a.width, a.height
    );
    // Success rates.
    report += "## Scripted experts\n\n| task | solved | rate | mean steps | step limit |\n|---|---|---|---|---|\n";
    for task in Task::ALL {
        let (mut ok, mut steps) = (0u64, 0u64);
        let mut failed = Vec::new();
        for seed in 0..a.seeds {
            let mut w = task.spawn(seed);
            let mut e = Expert::new(task, &w);
            let mut solved = None;
            for step in 0..task.step_limit() {
                let act = e.act(&w);
                let cmd = [
                    r3dp_sim::world::ArmCommand::decode(&act[..5], &w.grippers[0]),
                    r3dp_sim::world::ArmCommand::decode(&act[5..], &w.grippers[1]),
                ];
                w.step(cmd, config.control_dt);
                if task.success(&w) {
                    solved = Some(step + 1);
                    break;
                }
            }
            match solved {
                Some(s) => {
                    ok += 1;
                    steps += u64::from(s);
                }
                None => failed.push(seed),
            }
        }
        let rate = ok as f64 / a.seeds as f64 * 100.0;
        let mean = steps as f64 / ok.max(1) as f64;
        println!(
            "{task}: {ok}/{} ({rate:.0} %), mean {mean:.1} steps; failed seeds {failed:?}",
            a.seeds
        );
        report += &format!(
            "| {task} | {ok}/{} | {rate:.0} % | {mean:.1} | {} |\n",
            a.seeds,
            task.step_limit()
        );
    }
    if let Some(dir) = a.out {
        write_atomic(&dir.join("sim.md"), report.as_bytes())?;
    }
    Ok(())
}
