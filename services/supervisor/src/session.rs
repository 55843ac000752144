//! Session recording (`r3dp up … --record FILE`) and replay checks (`r3dp replay SESSION --check`).
//!
//! A session is an MCAP file with every wire message of a run, one channel per stream (`/frames`,
//! `/s3df`, `/r3df`, `/fused`, `/actions`), each message the header bytes followed by the payload —
//! or, for the large feature streams with `--record-digests`, by a [`Digest`] of it — plus a metadata
//! record `r3dp.session` that embeds the pipeline config, as dora's `.drec` does, so a replay can
//! rebuild the same pipeline. Beside the wire channels, frames and actions are also written in
//! Foxglove's schemas ([`r3dp_recording::foxglove`]: each view as PNG, K, proprio, action chunks), so
//! a session opens in Foxglove with both camera views and the action plot.

use r3dp_recording::{Recording, Schema, WIRE_ENCODING, Writer, foxglove};
use r3dp_schemas::{
    ActionChunkHeader, Delivery, FrameHeader, Namespace, PixelFormat, Recorded, Stream,
    TensorHeader, WireHeader,
};
use r3dp_transport::{PortOptions, ReadMode, Subscriber, Transport};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// Message encoding of a digested message: header bytes, then a [`Digest`].
pub const DIGEST_ENCODING: &str = "r3dp-digest";
const META: &str = "r3dp.session";
/// Values of the payload kept in a digest, evenly strided, for tolerance checks.
pub const SKETCH: usize = 64;

/// Session errors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Recording(#[from] r3dp_recording::Error),
    #[error(transparent)]
    Transport(#[from] r3dp_transport::Error),
    #[error("{path}: not a session: {why}")]
    NotASession { path: PathBuf, why: String },
}

/// A fixed-size summary of an `f32` payload: exact hash plus a strided sketch for tolerances.
#[derive(Debug, Clone, Copy, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Digest {
    /// FNV-1a 64 of the payload bytes.
    pub hash: u64,
    pub len: u64,
    pub sum: f64,
    pub sum_sq: f64,
    pub sketch: [f32; SKETCH],
}

impl Digest {
    pub fn of(payload: &[u8]) -> Self {
        let mut hash = 0xcbf2_9ce4_8422_2325u64;
        for &b in payload {
            hash = (hash ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
        let v = f32s(payload);
        let mut sketch = [0f32; SKETCH];
        if !v.is_empty() {
            for (k, s) in sketch.iter_mut().enumerate() {
                *s = v[k * v.len() / SKETCH];
            }
        }
        Self {
            hash,
            len: payload.len() as u64,
            sum: v.iter().map(|&x| f64::from(x)).sum(),
            sum_sq: v.iter().map(|&x| f64::from(x) * f64::from(x)).sum(),
            sketch,
        }
    }
}

fn f32s(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// What the recorder has written so far.
#[derive(Debug, Default)]
pub struct Progress {
    pub frames: AtomicU64,
    pub actions: AtomicU64,
}

type Subs = (
    Subscriber<FrameHeader>,
    Subscriber<TensorHeader>,
    Subscriber<TensorHeader>,
    Subscriber<TensorHeader>,
    Subscriber<ActionChunkHeader>,
);

fn put<H: WireHeader>(
    w: &mut Writer,
    (id, digest): (u16, bool),
    sub: &mut Subscriber<H>,
    mut also: impl FnMut(&mut Writer, u64, &H, &[u8]) -> Result<(), Error>,
) -> Result<u64, Error> {
    let mut n = 0;
    while let Some(s) = sub.try_next()? {
        let mut msg = bytemuck::bytes_of(s.header()).to_vec();
        if digest {
            msg.extend_from_slice(bytemuck::bytes_of(&Digest::of(s.payload())));
        } else {
            msg.extend_from_slice(s.payload());
        }
        let t = r3dp_schemas::clock::monotonic_ns();
        w.write(id, t, &msg)?;
        also(w, t, s.header(), s.payload())?;
        n += 1;
    }
    Ok(n)
}

/// The Foxglove view is a second copy for people: a failure there is logged, and the session (the
/// wire channels) goes on.
fn foxglove_failed(r: Result<(), Error>) {
    if let Err(e) = r {
        tracing::warn!(error = %e, "recording: a Foxglove message was not written");
    }
}

/// Camera names for Foxglove: the simulator's two (head, front), else `view<i>`.
fn view_names(views: u32) -> Vec<String> {
    match views {
        2 => vec!["head".into(), "front".into()],
        n => (0..n).map(|i| format!("view{i}")).collect(),
    }
}

/// The Foxglove view of a frame: each view as PNG, its K, the proprio values.
fn foxglove_frame(
    fox: &mut Option<foxglove::Channels>,
    w: &mut Writer,
    t: u64,
    h: &FrameHeader,
    payload: &[u8],
) -> Result<(), Error> {
    let fx = match fox {
        Some(f) => f,
        None => fox.insert(foxglove::Channels::add(w, &view_names(h.num_views), false)?),
    };
    let px = h.pixel_bytes();
    let Some(pixels) = payload.get(..px) else {
        return Ok(());
    };
    let planar: std::borrow::Cow<[u8]> = match PixelFormat::from_u32(h.pixel_format) {
        Some(PixelFormat::Rgb8) => {
            let plane = h.height as usize * h.width as usize;
            let mut out = vec![0u8; px];
            for (v, view) in pixels.chunks_exact(3 * plane).enumerate() {
                for (i, rgb) in view.chunks_exact(3).enumerate() {
                    for c in 0..3 {
                        out[v * 3 * plane + c * plane + i] = rgb[c];
                    }
                }
            }
            out.into()
        }
        _ => pixels.into(),
    };
    let proprio: Vec<f32> = payload
        .get(h.proprio_offset()..h.proprio_offset() + 4 * h.proprio_len as usize)
        .unwrap_or(&[])
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let views = (h.num_views as usize).min(r3dp_schemas::MAX_VIEWS);
    fx.write_frame(
        w,
        t,
        h.t_capture_ns,
        h.frame_id,
        h.width,
        h.height,
        &planar,
        &h.intrinsics[..views],
        &proprio,
    )?;
    Ok(())
}

/// A recorder thread subscribed to every stream of a namespace.
pub struct Recorder {
    stop: Arc<AtomicBool>,
    pub progress: Arc<Progress>,
    thread: Option<std::thread::JoinHandle<Result<PathBuf, Error>>>,
}

/// How the session was made (stored in its metadata).
#[derive(Debug, Clone)]
pub struct SessionInfo {
    /// The pipeline config text.
    pub config: String,
    pub mode: String,
    pub tau: u64,
    pub digests: bool,
}

const STREAMS: [(Stream, &str); 5] = [
    (Stream::Frames, "/frames"),
    (Stream::S3df, "/s3df"),
    (Stream::R3df, "/r3df"),
    (Stream::Fused, "/fused"),
    (Stream::Actions, "/actions"),
];

impl Recorder {
    /// Subscribes now (before the services start, so nothing is missed) and records until
    /// [`Recorder::finish`]. `lossless`: lockstep/naive delivery (the recorder may hold the pipeline
    /// back rather than lose a message).
    pub fn start(
        ns: &Namespace,
        path: &Path,
        info: SessionInfo,
        lossless: bool,
    ) -> Result<Self, Error> {
        let stop = Arc::new(AtomicBool::new(false));
        let progress = Arc::new(Progress::default());
        let (stop2, progress2) = (stop.clone(), progress.clone());
        let (ns, path) = (ns.clone(), path.to_owned());
        // iceoryx2 ports are not `Send`: the thread opens its own, and reports once it is subscribed.
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), Error>>(1);
        let thread = std::thread::spawn(move || {
            let setup = Self::open(&ns, &path, &info, lossless);
            let (tp, mut subs, mut w, ids) = match setup {
                Ok(x) => {
                    let _ = ready_tx.send(Ok(()));
                    x
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return Ok(path);
                }
            };
            let _tp = tp;
            let mut idle_rounds = 0;
            // Foxglove's view of frames and actions, beside the wire channels (created at the
            // first frame, which tells the number of views).
            let mut fox: Option<foxglove::Channels> = None;
            let none = |_: &mut Writer, _, _: &TensorHeader, _: &[u8]| Ok(());
            loop {
                let f = put(&mut w, ids[0], &mut subs.0, |w, t, h, p| {
                    foxglove_failed(foxglove_frame(&mut fox, w, t, h, p));
                    Ok(())
                })?;
                progress2.frames.fetch_add(f, Ordering::Relaxed);
                let mut n = f;
                n += put(&mut w, ids[1], &mut subs.1, none)?;
                n += put(&mut w, ids[2], &mut subs.2, none)?;
                n += put(&mut w, ids[3], &mut subs.3, none)?;
                let a = put(&mut w, ids[4], &mut subs.4, |w, t, h, p| {
                    if let Some(fx) = &fox {
                        let n = h.horizon as usize * h.action_dim as usize * 4;
                        let steps: Vec<f32> = p[..n.min(p.len())]
                            .chunks_exact(4)
                            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                            .collect();
                        let dim = h.action_dim as usize;
                        let r = fx.write_actions(w, t, h.t_obs_ns, h.obs_frame_id, dim, &steps);
                        foxglove_failed(r.map_err(Error::from));
                    }
                    Ok(())
                })?;
                progress2.actions.fetch_add(a, Ordering::Relaxed);
                n += a;
                if n == 0 {
                    // Drain what is in flight for a moment after the stop request.
                    if stop2.load(Ordering::Relaxed) {
                        idle_rounds += 1;
                        if idle_rounds > 20 {
                            break;
                        }
                    }
                    std::thread::sleep(std::time::Duration::from_millis(2));
                } else {
                    idle_rounds = 0;
                }
            }
            w.metadata(
                META,
                BTreeMap::from([
                    ("format".into(), "1".into()),
                    ("config".into(), info.config),
                    ("mode".into(), info.mode),
                    ("tau".into(), info.tau.to_string()),
                    ("digests".into(), info.digests.to_string()),
                ]),
            )?;
            Ok(w.finish()?)
        });
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e),
            Err(_) => panic!("recorder thread died during set-up"),
        }
        Ok(Self {
            stop,
            progress,
            thread: Some(thread),
        })
    }

    #[allow(clippy::type_complexity)]
    fn open(
        ns: &Namespace,
        path: &Path,
        info: &SessionInfo,
        lossless: bool,
    ) -> Result<(Transport, Subs, Writer, [(u16, bool); 5]), Error> {
        let tp = Transport::new(ns, "recorder")?;
        let d = |s: Stream| {
            if lossless {
                Delivery::Lossless { depth: 8 }
            } else {
                match s.realtime_delivery() {
                    Delivery::Latest => Delivery::Queue { depth: 8 },
                    other => other,
                }
            }
        };
        let o = |s: Stream| PortOptions::default().delivery(d(s));
        let subs = (
            tp.subscriber::<FrameHeader>(Stream::Frames, ReadMode::Queue, o(Stream::Frames))?,
            tp.subscriber::<TensorHeader>(Stream::S3df, ReadMode::Queue, o(Stream::S3df))?,
            tp.subscriber::<TensorHeader>(Stream::R3df, ReadMode::Queue, o(Stream::R3df))?,
            tp.subscriber::<TensorHeader>(Stream::Fused, ReadMode::Queue, o(Stream::Fused))?,
            tp.subscriber::<ActionChunkHeader>(
                Stream::Actions,
                ReadMode::Queue,
                o(Stream::Actions),
            )?,
        );
        let mut w = Writer::create(path)?;
        let mut ids = [(0u16, false); 5];
        for (k, (s, topic)) in STREAMS.into_iter().enumerate() {
            let (name, digest) = match s {
                Stream::Frames => (FrameHeader::wire_type_name(), false),
                Stream::Actions => (ActionChunkHeader::wire_type_name(), false),
                Stream::Fused => (TensorHeader::wire_type_name(), false),
                _ => (TensorHeader::wire_type_name(), info.digests),
            };
            let enc = if digest {
                DIGEST_ENCODING
            } else {
                WIRE_ENCODING
            };
            let id = w.channel(
                topic,
                Schema::wire(
                    name,
                    "#[repr(C)] header bytes, then the payload (or a Digest)",
                ),
                enc,
                &BTreeMap::new(),
            )?;
            ids[k] = (id, digest);
        }
        Ok((tp, subs, w, ids))
    }

    /// Stops after the messages in flight and writes the file.
    pub fn finish(mut self) -> Result<PathBuf, Error> {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .expect("finish once")
            .join()
            .unwrap_or_else(|_| panic!("recorder thread panicked"))
    }
}

/// A recorded session, read back.
pub struct Session {
    pub path: PathBuf,
    pub config: String,
    pub mode: String,
    pub tau: u64,
    pub digests: bool,
    rec: Recording,
}

impl Session {
    pub fn read(path: &Path) -> Result<Self, Error> {
        Self::from_recording(path, Recording::read(path)?)
    }

    /// A session file's bytes (`path` names it in errors).
    pub fn parse(path: &Path, bytes: &[u8]) -> Result<Self, Error> {
        Self::from_recording(path, Recording::parse(path, bytes)?)
    }

    fn from_recording(path: &Path, rec: Recording) -> Result<Self, Error> {
        let bad = |why: String| Error::NotASession {
            path: path.to_owned(),
            why,
        };
        let m = rec
            .metadata
            .get(META)
            .ok_or_else(|| bad(format!("no {META:?} metadata record")))?;
        let get = |k: &str| {
            m.get(k)
                .cloned()
                .ok_or_else(|| bad(format!("metadata has no {k:?}")))
        };
        Ok(Self {
            path: path.to_owned(),
            config: get("config")?,
            mode: get("mode")?,
            tau: get("tau")?
                .parse()
                .map_err(|_| bad("metadata tau is not a number".into()))?,
            digests: get("digests")? == "true",
            rec,
        })
    }

    /// Messages of `topic` keyed by frame id, in order: (header ids, payload or digest).
    fn by_frame(&self, topic: &str) -> Result<BTreeMap<u64, Vec<Item>>, Error> {
        let mut out: BTreeMap<u64, Vec<Item>> = BTreeMap::new();
        let digest = self
            .rec
            .channel(topic)
            .is_some_and(|c| c.message_encoding == DIGEST_ENCODING);
        for (i, m) in self.rec.on(topic).enumerate() {
            let bad = |why: String| Error::NotASession {
                path: self.path.clone(),
                why: format!("{topic} message {i}: {why}"),
            };
            let (frame, key, n) = match topic {
                "/frames" => {
                    let (h, n) =
                        FrameHeader::from_recorded(&m.data).map_err(|e| bad(e.to_string()))?;
                    // Geometry is part of what must match; timing is not.
                    let mut g = bytemuck::bytes_of(&h.intrinsics).to_vec();
                    g.extend_from_slice(bytemuck::bytes_of(&h.extrinsics));
                    let mut body = g;
                    body.extend_from_slice(&m.data[n..]);
                    out.entry(h.frame_id).or_default().push(Item {
                        key: 0,
                        body: Body::Bytes(body),
                    });
                    continue;
                }
                "/actions" => {
                    let (h, n) = ActionChunkHeader::from_recorded(&m.data)
                        .map_err(|e| bad(e.to_string()))?;
                    (h.obs_frame_id, 0, n)
                }
                _ => {
                    let (h, n) =
                        TensorHeader::from_recorded(&m.data).map_err(|e| bad(e.to_string()))?;
                    (h.source_frame_id, h.keyframe_id, n)
                }
            };
            let rest = &m.data[n..];
            let body = if digest {
                Body::Digest(Box::new(
                    bytemuck::try_pod_read_unaligned(rest)
                        .map_err(|_| bad(format!("digest has {} bytes", rest.len())))?,
                ))
            } else {
                Body::Bytes(rest.to_vec())
            };
            out.entry(frame).or_default().push(Item { key, body });
        }
        Ok(out)
    }

    /// Frames recorded.
    pub fn frame_count(&self) -> usize {
        self.rec.on("/frames").count()
    }
}

#[derive(Debug, Clone)]
enum Body {
    Bytes(Vec<u8>),
    Digest(Box<Digest>),
}

#[derive(Debug, Clone)]
struct Item {
    /// Key-frame id (tensors), else 0.
    key: u64,
    body: Body,
}

/// Per-stage tolerance: exact by default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tolerance {
    pub max_abs: f64,
    pub min_cosine: f64,
}

impl Tolerance {
    pub const EXACT: Self = Self {
        max_abs: 0.0,
        min_cosine: 1.0,
    };

    fn exact(&self) -> bool {
        *self == Self::EXACT
    }
}

/// The first place a replay differs from its recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Divergence {
    pub stage: String,
    pub frame: u64,
    pub what: String,
}

impl std::fmt::Display for Divergence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "stage {}, frame {}: {}",
            self.stage, self.frame, self.what
        )
    }
}

/// Outcome of comparing two sessions.
#[derive(Debug, Clone)]
pub struct Comparison {
    /// Messages compared per stage.
    pub compared: BTreeMap<String, usize>,
    /// Largest |Δ| seen per stage.
    pub max_abs: BTreeMap<String, f64>,
    pub first_divergence: Option<Divergence>,
}

/// Stages in pipeline order: the first divergence is the earliest frame, and within it the earliest stage.
pub const STAGES: [&str; 5] = ["frames", "s3df", "r3df", "fused", "actions"];

/// Compares `replay` against `recorded`, stage by stage and frame by frame.
pub fn compare(
    recorded: &Session,
    replay: &Session,
    tolerance: &BTreeMap<String, Tolerance>,
) -> Result<Comparison, Error> {
    let mut maps = Vec::new();
    for s in STAGES {
        let t = format!("/{s}");
        maps.push((s, recorded.by_frame(&t)?, replay.by_frame(&t)?));
    }
    let frames: std::collections::BTreeSet<u64> = maps
        .iter()
        .flat_map(|(_, a, b)| a.keys().chain(b.keys()).copied())
        .collect();
    let mut cmp = Comparison {
        compared: BTreeMap::new(),
        max_abs: BTreeMap::new(),
        first_divergence: None,
    };
    for &frame in &frames {
        for (stage, a, b) in &maps {
            let tol = tolerance.get(*stage).copied().unwrap_or(Tolerance::EXACT);
            let (ra, rb) = (a.get(&frame), b.get(&frame));
            let (na, nb) = (ra.map_or(0, Vec::len), rb.map_or(0, Vec::len));
            let diverge = |what: String| Divergence {
                stage: (*stage).to_owned(),
                frame,
                what,
            };
            let found = if na != nb {
                Some(diverge(format!(
                    "recorded {na} message(s), replay produced {nb}"
                )))
            } else {
                let mut d = None;
                for (x, y) in ra.into_iter().flatten().zip(rb.into_iter().flatten()) {
                    *cmp.compared.entry((*stage).to_owned()).or_default() += 1;
                    let body = differ(&x.body, &y.body, tol, &mut cmp, stage);
                    if x.key != y.key {
                        d = Some(diverge(format!(
                            "key frame {} recorded, {} replayed",
                            x.key, y.key
                        )));
                    } else if let Some(what) = body {
                        d = Some(diverge(what));
                    }
                    if d.is_some() {
                        break;
                    }
                }
                d
            };
            if let Some(d) = found
                && cmp.first_divergence.is_none()
            {
                cmp.first_divergence = Some(d);
            }
        }
    }
    Ok(cmp)
}

fn differ(x: &Body, y: &Body, tol: Tolerance, cmp: &mut Comparison, stage: &str) -> Option<String> {
    let (a, b, exact_equal) = match (x, y) {
        (Body::Bytes(a), Body::Bytes(b)) => {
            if a.len() != b.len() {
                return Some(format!("{} bytes recorded, {} replayed", a.len(), b.len()));
            }
            (f32s(a), f32s(b), a == b)
        }
        (Body::Digest(a), Body::Digest(b)) => {
            if a.len != b.len {
                return Some(format!("{} bytes recorded, {} replayed", a.len, b.len));
            }
            (a.sketch.to_vec(), b.sketch.to_vec(), a.hash == b.hash)
        }
        _ => return Some("one side is a digest, the other full data".into()),
    };
    let max_abs = a
        .iter()
        .zip(&b)
        .map(|(p, q)| f64::from((p - q).abs()))
        .fold(0.0, f64::max);
    let e = cmp.max_abs.entry(stage.to_owned()).or_insert(0.0);
    *e = e.max(max_abs);
    if exact_equal {
        return None;
    }
    let dot: f64 = a
        .iter()
        .zip(&b)
        .map(|(p, q)| f64::from(*p) * f64::from(*q))
        .sum();
    let na: f64 = a.iter().map(|p| f64::from(*p).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|p| f64::from(*p).powi(2)).sum::<f64>().sqrt();
    let cosine = if na == 0.0 || nb == 0.0 {
        f64::from(u8::from(na == nb))
    } else {
        dot / (na * nb)
    };
    if tol.exact() || max_abs > tol.max_abs || cosine < tol.min_cosine {
        Some(format!(
            "not bit-exact: max |Δ| = {max_abs:.3e}, cosine = {cosine:.6} (tolerance: max |Δ| ≤ {}, cosine ≥ {})",
            tol.max_abs, tol.min_cosine
        ))
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use r3dp_recording::{Channel, Message};

    /// A session in memory: one tensor message for frame 3 per `(topic, values)`, full payloads or
    /// digests.
    fn session(streams: &[(&str, &[f32])], digests: bool) -> Session {
        let mut rec = Recording {
            path: PathBuf::from("mem.mcap"),
            ..Default::default()
        };
        for (id, (topic, values)) in (1u16..).zip(streams) {
            let mut h = TensorHeader {
                source_frame_id: 3,
                keyframe_id: 0,
                ..Default::default()
            };
            h.meta.schema_version = r3dp_schemas::SCHEMA_VERSION;
            let payload: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
            let mut data = bytemuck::bytes_of(&h).to_vec();
            if digests {
                data.extend_from_slice(bytemuck::bytes_of(&Digest::of(&payload)));
            } else {
                data.extend_from_slice(&payload);
            }
            rec.channels.insert(
                id,
                Channel {
                    id,
                    topic: (*topic).into(),
                    message_encoding: if digests {
                        DIGEST_ENCODING
                    } else {
                        WIRE_ENCODING
                    }
                    .into(),
                    schema_name: TensorHeader::wire_type_name().into(),
                    schema_encoding: String::new(),
                    schema_data: Vec::new(),
                    metadata: BTreeMap::new(),
                },
            );
            rec.messages.push(Message {
                channel: id,
                sequence: u32::from(id),
                log_time: 0,
                data,
            });
        }
        Session {
            path: PathBuf::from("mem.mcap"),
            config: String::new(),
            mode: "lockstep".into(),
            tau: 8,
            digests,
            rec,
        }
    }

    /// 256 values around ±0.5.
    fn values() -> Vec<f32> {
        (0..256).map(|i| 0.5 * (i as f32 * 0.37).sin()).collect()
    }

    const TOL: Tolerance = Tolerance {
        max_abs: 1e-3,
        min_cosine: 0.9999,
    };

    /// Compares a recording with `/s3df` = `/r3df` = [`values`] against a replay whose `/r3df` is
    /// `replayed`, with `tol` on r3df (none: bit-exact).
    fn check(replayed: &[f32], tol: Option<Tolerance>, digests: bool) -> Comparison {
        let v = values();
        let recorded = session(&[("/s3df", &v), ("/r3df", &v)], digests);
        let replay = session(&[("/s3df", &v), ("/r3df", replayed)], digests);
        let tolerance: BTreeMap<String, Tolerance> =
            tol.map(|t| ("r3df".to_owned(), t)).into_iter().collect();
        compare(&recorded, &replay, &tolerance).unwrap()
    }

    fn nudged(i: usize, by: f32) -> Vec<f32> {
        let mut v = values();
        v[i] += by;
        v
    }

    #[test]
    fn identical_sessions_pass_even_bit_exact() {
        for digests in [false, true] {
            let c = check(&values(), None, digests);
            assert_eq!(c.first_divergence, None);
            assert_eq!((c.compared["s3df"], c.compared["r3df"]), (1, 1));
            assert_eq!(c.max_abs["r3df"], 0.0);
        }
    }

    #[test]
    fn a_perturbation_within_the_tolerance_passes_and_one_beyond_it_fails() {
        // Element 8 is in the digest's sketch too (every 4th of 256 values).
        for digests in [false, true] {
            let within = check(&nudged(8, 5e-4), Some(TOL), digests);
            assert_eq!(within.first_divergence, None, "digests {digests}");
            let seen = within.max_abs["r3df"];
            assert!((seen - 5e-4).abs() < 1e-6, "{seen}");

            let beyond = check(&nudged(8, 5e-3), Some(TOL), digests);
            let d = beyond.first_divergence.expect("5e-3 > max_abs 1e-3");
            assert_eq!((d.stage.as_str(), d.frame), ("r3df", 3), "{d}");
            assert!(d.what.contains("max |Δ| = 5.000e-3"), "{d}");
            // The untouched stage is compared and clean.
            assert_eq!(beyond.max_abs["s3df"], 0.0);
        }
        // Every value off by less than max_abs, but together too far in direction: the cosine
        // bound catches it.
        let small: Vec<f32> = values().iter().map(|x| x * 0.02).collect();
        let recorded = session(&[("/r3df", &small)], false);
        let wobbly: Vec<f32> = small
            .iter()
            .enumerate()
            .map(|(i, x)| x + if i % 2 == 0 { 9e-4 } else { -9e-4 })
            .collect();
        let replay = session(&[("/r3df", &wobbly)], false);
        let tol = BTreeMap::from([("r3df".to_owned(), TOL)]);
        let c = compare(&recorded, &replay, &tol).unwrap();
        let d = c.first_divergence.expect("cosine below 0.9999");
        assert!(c.max_abs["r3df"] <= TOL.max_abs, "{}", c.max_abs["r3df"]);
        assert!(d.what.contains("cosine = 0.99"), "{d}");
    }

    #[test]
    fn bit_exact_mode_fails_on_any_perturbation() {
        for digests in [false, true] {
            let mut one_ulp = values();
            one_ulp[8] = f32::from_bits(one_ulp[8].to_bits() + 1);
            for replayed in [one_ulp, nudged(8, 5e-4)] {
                let exact = Some(Tolerance::EXACT);
                for tol in [None, exact] {
                    let d = check(&replayed, tol, digests)
                        .first_divergence
                        .expect("bit-exact by default");
                    assert_eq!(d.stage, "r3df", "{d}");
                    assert!(d.what.contains("not bit-exact"), "{d}");
                }
            }
        }
        // A value outside the digest's sketch still fails bit-exact through the hash.
        let d = check(&nudged(9, 5e-4), None, true).first_divergence;
        assert!(d.is_some_and(|d| d.stage == "r3df"));
        // …and is invisible to a tolerance on the sketch (documented digest behaviour).
        assert_eq!(
            check(&nudged(9, 5e-1), Some(TOL), true).first_divergence,
            None
        );
    }
}
