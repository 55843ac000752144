//! `r3dp`: the user's entry point to the R3DP runtime, and the one binary of every service: the
//! supervisor starts each as `r3dp <service> --config RESOLVED.toml --node ID` (one binary links
//! candle once instead of six times).
//!
//! Exit codes: 0 ok, 1 runtime failure, 2 usage or configuration error.

mod demo;
mod sim_cmd;
mod train_cmd;
mod up_cmd;
mod vggt_cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "r3dp",
    version,
    about = "R3DP real-time 3D-aware policy runtime"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Launch the pipeline from a config (default: the embedded simulator pipeline), supervise it,
    /// and print the per-stage latency table when it ends.
    Up(up_cmd::UpArgs),
    /// Replay a recorded session through the pipeline (lockstep) and compare every stage's outputs
    /// with the recording.
    Replay(up_cmd::ReplayArgs),
    /// Validate a pipeline config without starting anything.
    Check(up_cmd::CheckArgs),
    /// The transport demo: a synthetic two-view camera process streams frames through iceoryx2
    /// shared memory to this process, which checks every frame and prints the latency table.
    Demo(demo::DemoArgs),
    /// VGGT, the slow encoder: run it offline (e.g. to cache teacher features for TFPNet training).
    Vggt {
        #[command(subcommand)]
        cmd: VggtCmd,
    },
    /// Record scripted-expert episodes of a simulator task as MCAP files.
    Record(sim_cmd::RecordArgs),
    /// Train a network of the stack from recorded episodes (`configs/train/<job>.toml`).
    Train {
        #[command(subcommand)]
        cmd: TrainCmd,
    },
    /// Evaluate a trained network on held-out episodes.
    Eval {
        #[command(subcommand)]
        cmd: EvalCmd,
    },
    /// The built-in simulator.
    Sim {
        #[command(subcommand)]
        cmd: SimCmd,
    },
    /// Internal: the synthetic camera process of the demo.
    #[command(hide = true)]
    DemoCamera(demo::CameraArgs),
    /// Service: the camera (frames out, action chunks in). Started by `r3dp up`.
    Camera(r3dp_pipeline::camera::CameraArgs),
    /// Service: the slow encoder (VGGT on key frames → S3DF). Started by `r3dp up`.
    SlowEncoder(r3dp_pipeline::slow_encoder::SlowArgs),
    /// Service: the fast encoder (TFPNet on every frame → R3DF). Started by `r3dp up`.
    FastEncoder(r3dp_pipeline::ServiceArgs),
    /// Service: the fuser (ResNet + MVFF with PRoPE → fused embedding). Started by `r3dp up`.
    Fuser(r3dp_pipeline::ServiceArgs),
    /// Service: the policy (DDIM → action chunk). Started by `r3dp up`.
    Policy(r3dp_pipeline::ServiceArgs),
}

impl Cmd {
    /// The name the process logs under: the service's, or `r3dp`.
    fn log_name(&self) -> &'static str {
        use r3dp_schemas::Stage;
        match self {
            Cmd::Camera(_) => Stage::Camera.service_name(),
            Cmd::SlowEncoder(_) => Stage::SlowEncoder.service_name(),
            Cmd::FastEncoder(_) => Stage::FastEncoder.service_name(),
            Cmd::Fuser(_) => Stage::Fuser.service_name(),
            Cmd::Policy(_) => Stage::Policy.service_name(),
            _ => "r3dp",
        }
    }
}

#[derive(Subcommand)]
enum SimCmd {
    /// Render both views of a task (optionally after some expert steps) to PNG.
    Snapshot(sim_cmd::SnapshotArgs),
}

#[derive(Subcommand)]
enum TrainCmd {
    /// The slow system's teacher: VGGT (aggregator, depth and point heads) on rendered depth and
    /// point maps.
    Vggt(train_cmd::TrainArgs),
    /// The fast system: TFPNet distilled from the frozen teacher over 4-frame roll-outs.
    Tfpnet(train_cmd::TrainArgs),
    /// A policy of the paper's ablation table (dp-single … r3dp) on one task's expert episodes.
    Policy(train_cmd::TrainPolicyArgs),
    /// Write a run's EMA weights as the file to ship (optionally f16).
    Export(train_cmd::ExportArgs),
}

#[derive(Subcommand)]
enum EvalCmd {
    /// Depth AbsRel, δ < 1.25 and point error of a trained teacher, with two baselines.
    Vggt(train_cmd::EvalVggtArgs),
    /// TFPNet's cosine to the teacher versus gap and roll-out length, against reuse and no key
    /// frame, and its features decoded to depth.
    Tfpnet(train_cmd::EvalTfpnetArgs),
    /// A policy's success rate in closed loop in the simulator (Wilson 95 % interval), with
    /// eval_info.json and a roll-out GIF.
    Policy(train_cmd::EvalPolicyArgs),
    /// Two runs' episodes (live episodes.json or eval_info.json) paired by seed: agreement, the
    /// first difference and the exact McNemar test.
    Compare(train_cmd::CompareArgs),
}

#[derive(Subcommand)]
enum VggtCmd {
    /// Aggregator layers, backbone patch tokens, depth and confidence of a stack of images.
    Run(vggt_cmd::RunArgs),
}

fn main() {
    r3dp_nn::retain_freed_memory();
    let cmd = Cli::parse().cmd;
    r3dp_telemetry::init(cmd.log_name(), r3dp_telemetry::LogFormat::from_env());
    let result = match cmd {
        Cmd::Up(a) => match up_cmd::up(a) {
            Ok(code) => std::process::exit(code),
            Err(e) => Err(e),
        },
        Cmd::Check(a) => std::process::exit(up_cmd::check(a)),
        Cmd::Replay(a) => match up_cmd::replay(a) {
            Ok(code) => std::process::exit(code),
            Err(e) => Err(e),
        },
        Cmd::Demo(a) => demo::run(a),
        Cmd::DemoCamera(a) => demo::camera(a),
        Cmd::Record(a) => sim_cmd::record(a),
        Cmd::Sim {
            cmd: SimCmd::Snapshot(a),
        } => sim_cmd::snapshot(a),
        Cmd::Vggt {
            cmd: VggtCmd::Run(a),
        } => vggt_cmd::run(a),
        Cmd::Train { cmd } => match cmd {
            TrainCmd::Vggt(a) => match train_cmd::train_vggt(a) {
                Ok(code) => std::process::exit(code),
                Err(e) => Err(e),
            },
            TrainCmd::Export(a) => train_cmd::export(a),
            TrainCmd::Tfpnet(a) => match train_cmd::train_tfpnet(a) {
                Ok(code) => std::process::exit(code),
                Err(e) => Err(e),
            },
            TrainCmd::Policy(a) => match train_cmd::train_policy(a) {
                Ok(code) => std::process::exit(code),
                Err(e) => Err(e),
            },
        },
        Cmd::Eval { cmd } => match cmd {
            EvalCmd::Vggt(a) => train_cmd::eval_vggt(a),
            EvalCmd::Tfpnet(a) => train_cmd::eval_tfpnet(a),
            EvalCmd::Policy(a) => match train_cmd::eval_policy(a) {
                Ok(code) => std::process::exit(code),
                Err(e) => Err(e),
            },
            EvalCmd::Compare(a) => match train_cmd::eval_compare(a) {
                Ok(code) => std::process::exit(code),
                Err(e) => Err(e),
            },
        },
        Cmd::Camera(a) => r3dp_pipeline::camera::run(a),
        Cmd::SlowEncoder(a) => r3dp_pipeline::slow_encoder::run(a),
        Cmd::FastEncoder(a) => r3dp_pipeline::fast_encoder::run(a),
        Cmd::Fuser(a) => r3dp_pipeline::fuser::run(a),
        Cmd::Policy(a) => r3dp_pipeline::policy::run(a),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
