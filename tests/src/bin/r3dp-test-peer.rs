//! A second process for the transport integration tests: publishes or receives on a namespace.
//!
//! Exit codes: 0 ok, 1 runtime failure (including a failed check), 2 usage or open error.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand, ValueEnum};
use r3dp_schemas::{FrameHeader, Namespace, Stream, TensorHeader, WireHeader};
use r3dp_transport::{Delivery, PortOptions, ReadMode, Transport, pattern, shutdown};
use std::time::Duration;

#[derive(Parser)]
struct Args {
    /// Pipeline namespace (isolates the test).
    #[arg(long)]
    ns: String,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Clone, Copy, ValueEnum)]
enum DeliveryArg {
    Lossless,
    Queue,
    Latest,
}

impl DeliveryArg {
    fn delivery(self) -> Delivery {
        match self {
            DeliveryArg::Lossless => Delivery::Lossless { depth: 4 },
            DeliveryArg::Queue => Delivery::Queue { depth: 4 },
            DeliveryArg::Latest => Delivery::Latest,
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum HeaderArg {
    Frame,
    Tensor,
}

#[derive(Subcommand)]
enum Cmd {
    /// Publish pattern frames on `frames`.
    PublishFrames {
        /// Frames to send; 0 = until SIGTERM.
        #[arg(long, default_value_t = 1000)]
        count: u64,
        /// First frame id.
        #[arg(long, default_value_t = 0)]
        start_id: u64,
        #[arg(long, default_value_t = 2)]
        views: u32,
        #[arg(long, default_value_t = 168)]
        height: u32,
        #[arg(long, default_value_t = 308)]
        width: u32,
        /// Pause between frames, µs.
        #[arg(long, default_value_t = 0)]
        period_us: u64,
        #[arg(long, value_enum, default_value = "lossless")]
        delivery: DeliveryArg,
        /// Wait for this many subscribers before the first frame.
        #[arg(long, default_value_t = 1)]
        wait_subscribers: usize,
        /// After the last frame, stay alive this long, refreshing connections (for late joiners).
        #[arg(long, default_value_t = 0)]
        linger_ms: u64,
    },
    /// Receive frames until SIGTERM (to test clean shutdown).
    SubscribeForever,
    /// Open `frames` with the given header and report the outcome.
    Open {
        #[arg(long, value_enum)]
        header: HeaderArg,
    },
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        let usage = e.chain().any(|c| {
            matches!(
                c.downcast_ref::<r3dp_transport::Error>(),
                Some(
                    r3dp_transport::Error::HeaderMismatch { .. }
                        | r3dp_transport::Error::Open { .. }
                )
            )
        });
        std::process::exit(if usage { 2 } else { 1 });
    }
}

fn run(args: Args) -> Result<()> {
    let ns = Namespace::new(&args.ns)?;
    let tp = Transport::new(&ns, "test-peer")?;
    match args.cmd {
        Cmd::PublishFrames {
            count,
            start_id,
            views,
            height,
            width,
            period_us,
            delivery,
            wait_subscribers,
            linger_ms,
        } => {
            let probe = pattern::frame_header(0, views, height, width, 0);
            let bytes = probe.payload_bytes()?;
            let opts = PortOptions::new(bytes).delivery(delivery.delivery());
            let mut publisher = tp.publisher::<FrameHeader>(Stream::Frames, opts)?;
            if !publisher.wait_for_subscribers(wait_subscribers, Duration::from_secs(30))? {
                bail!("no subscriber within 30 s");
            }
            let mut id = start_id;
            while (count == 0 || id < start_id + count) && !shutdown::requested() {
                let mut loan = publisher.loan(bytes)?;
                pattern::fill(id, loan.payload_mut());
                *loan.header_mut() = pattern::frame_header(id, views, height, width, 0);
                loan.send().context("send")?;
                id += 1;
                if period_us > 0 {
                    std::thread::sleep(Duration::from_micros(period_us));
                }
            }
            println!("sent {}", id - start_id);
            let until = std::time::Instant::now() + Duration::from_millis(linger_ms);
            while std::time::Instant::now() < until && !shutdown::requested() {
                publisher.update_connections()?;
                std::thread::sleep(Duration::from_millis(5));
            }
        }
        Cmd::SubscribeForever => {
            let mut sub = tp.subscriber::<FrameHeader>(
                Stream::Frames,
                ReadMode::Queue,
                PortOptions::default(),
            )?;
            println!("ready");
            while !shutdown::requested() {
                let _ = sub.wait_next(Duration::from_secs(60))?;
            }
            println!("clean exit");
        }
        Cmd::Open { header } => {
            match header {
                HeaderArg::Frame => {
                    tp.subscriber::<FrameHeader>(
                        Stream::Frames,
                        ReadMode::Queue,
                        PortOptions::default(),
                    )?;
                }
                HeaderArg::Tensor => {
                    tp.subscriber::<TensorHeader>(
                        Stream::Frames,
                        ReadMode::Queue,
                        PortOptions::default(),
                    )?;
                }
            }
            println!("opened");
        }
    }
    Ok(())
}
