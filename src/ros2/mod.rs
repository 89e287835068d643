//! `rcfusion ros2`: a ROS 2 node over DDS (`ros2-client` on RustDDS, no ROS installation
//! needed). It reads a camera driver's colour and registered depth images and camera info,
//! and a detector's regions, pairs them by stamp, classifies every region of a frame in one
//! job on [`serve`]'s inference thread, and publishes the labelled detections with the
//! frame's header.
//!
//! Four threads, each bounded: DDS reading and pairing (this one); preparing a paired frame's
//! regions (cutting, back-projecting normals); the network ([`serve::batcher`]); publishing
//! the answers in order. A frame that arrives while the preparing thread is behind waits in a
//! queue of `--queue` frames, whose oldest is dropped (and counted) when it is full.

pub mod msgs;
pub mod pairing;

use std::collections::VecDeque;
use std::net::IpAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, sync_channel};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result, anyhow, bail};
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::{
    Context, MessageTypeName, Name, NodeName, NodeOptions, Publisher, QosProfile, Subscription,
    qos::History,
};
use serde::Serialize;
use serde::de::DeserializeOwned;
use tokio::sync::oneshot;

use crate::data::depth::Intrinsics;
use crate::predict::{InputSpec, PixelBox, Prediction};
use crate::progress::say;
use crate::serve::batcher::{self, Answer, Batching, Job, Queue};
use crate::serve::{self, Open, metrics::Metrics};
use msgs::{BoundingBox2D, CameraInfo, Detection2D, Detection2DArray, Header, Image};
use pairing::{Paired, Pairing};

/// The topics the node reads and writes.
#[derive(Debug, Clone)]
pub struct Topics {
    pub rgb: String,
    pub depth: String,
    pub camera_info: String,
    /// An upstream detector's `vision_msgs/Detection2DArray`; without it, [`Options::boxes`].
    pub regions: Option<String>,
    pub detections: String,
}

/// What the node does.
#[derive(Debug, Clone)]
pub struct Options {
    pub topics: Topics,
    pub node_name: String,
    /// The DDS domain (`ROS_DOMAIN_ID`).
    pub domain_id: u16,
    /// The addresses of this machine's interfaces DDS discovers and talks on (empty: all).
    pub networks: Vec<IpAddr>,
    /// Without a regions topic, the boxes classified in every frame (none: the whole frame).
    pub boxes: Option<Vec<PixelBox>>,
    /// The colour camera's intrinsics, overriding its camera info.
    pub intrinsics: Option<Intrinsics>,
    /// How far apart in stamp a colour image and its depth image (and regions) may be.
    pub slop: Duration,
    /// Messages waiting per input topic, and paired frames waiting to be prepared.
    pub queue: usize,
    pub top_k: usize,
    /// The most regions in one forward pass.
    pub max_batch: usize,
    /// A stats line every this many frames answered (none: only when stopping).
    pub stats_every: Option<u64>,
    /// Stats lines as JSON on stdout rather than text on stderr.
    pub json: bool,
}

/// A message as it arrived.
struct Arrived<T> {
    message: T,
    at: Instant,
}

type PairedFrame = Paired<Arrived<Image>, Arrived<Image>, Arrived<Detection2DArray>>;

/// A paired frame waiting to be prepared, with the intrinsics it is back-projected through.
struct Ready {
    frame: PairedFrame,
    intrinsics: Intrinsics,
    /// When its last part arrived.
    complete: Instant,
}

/// The paired frames waiting for the preparing thread, at most `capacity`: a full backlog
/// drops its oldest, since a robot wants the newest frame answered.
struct Backlog {
    state: Mutex<(VecDeque<Ready>, bool)>,
    ready: Condvar,
    capacity: usize,
}

impl Backlog {
    fn new(capacity: usize) -> Self {
        Backlog {
            state: Mutex::new((VecDeque::with_capacity(capacity), false)),
            ready: Condvar::new(),
            capacity: capacity.max(1),
        }
    }

    /// Queues a frame; whether an older one was dropped for it.
    fn push(&self, frame: Ready) -> bool {
        let mut state = self.state.lock().expect("backlog lock");
        let dropped = state.0.len() == self.capacity && state.0.pop_front().is_some();
        state.0.push_back(frame);
        self.ready.notify_one();
        dropped
    }

    /// The oldest frame, waiting for one; none once closed and empty.
    fn pop(&self) -> Option<Ready> {
        let mut state = self.state.lock().expect("backlog lock");
        loop {
            if let Some(frame) = state.0.pop_front() {
                return Some(frame);
            }
            if state.1 {
                return None;
            }
            state = self.ready.wait(state).expect("backlog lock");
        }
    }

    fn close(&self) {
        self.state.lock().expect("backlog lock").1 = true;
        self.ready.notify_all();
    }
}

/// What the node counted, for the stats lines.
#[derive(Debug, Default, Clone, Serialize)]
pub struct Stats {
    /// Colour images received.
    pub frames_in: u64,
    /// Colour images paired with their depth (and regions).
    pub paired: u64,
    /// Colour images never paired: overflowed their queue or left without a partner.
    pub unpaired: u64,
    /// Paired frames dropped because the node was behind.
    pub dropped: u64,
    /// Messages, frames and regions skipped as bad (logged).
    pub skipped: u64,
    /// Detection arrays published, one per frame answered.
    pub frames_out: u64,
    /// Detections in them.
    pub detections_out: u64,
    /// From a frame's last part arriving to its detections being published, over the frames
    /// since the last stats line.
    pub latency_p50_ms: Option<f64>,
    pub latency_p99_ms: Option<f64>,
}

/// The counts, shared by the threads, and the latencies since the last stats line.
#[derive(Default)]
struct Counters {
    stats: Mutex<(Stats, Vec<f64>)>,
}

impl Counters {
    fn add(&self, f: impl FnOnce(&mut Stats)) {
        f(&mut self.stats.lock().expect("stats lock").0);
    }

    /// A frame answered `latency` after it was complete; the stats to print, every `every`.
    fn answered(&self, detections: usize, latency: Duration, every: Option<u64>) -> Option<Stats> {
        let mut guard = self.stats.lock().expect("stats lock");
        let (stats, window) = &mut *guard;
        stats.frames_out += 1;
        stats.detections_out += detections as u64;
        // A bounded window: a node that prints no stats for days keeps its newest latencies.
        if window.len() == 1 << 16 {
            window.drain(..1 << 15);
        }
        window.push(latency.as_secs_f64() * 1000.0);
        every
            .filter(|&n| stats.frames_out.is_multiple_of(n))
            .map(|_| Self::line(stats, window))
    }

    /// The stats now, with the window's percentiles, starting a new window.
    fn take_line(&self) -> Stats {
        let mut guard = self.stats.lock().expect("stats lock");
        let (stats, window) = &mut *guard;
        Self::line(stats, window)
    }

    fn line(stats: &Stats, window: &mut Vec<f64>) -> Stats {
        window.sort_by(f64::total_cmp);
        let at = |q: f64| {
            (!window.is_empty()).then(|| window[((window.len() - 1) as f64 * q).round() as usize])
        };
        let line = Stats {
            latency_p50_ms: at(0.5),
            latency_p99_ms: at(0.99),
            ..stats.clone()
        };
        window.clear();
        line
    }
}

fn print_stats(stats: &Stats, json: bool) {
    if json {
        println!("{}", serde_json::to_string(stats).expect("stats serialise"));
        return;
    }
    let ms = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.1} ms"));
    say(format_args!(
        "ros2: {} frames in, {} paired ({} unpaired), {} dropped behind, {} skipped, {} answered ({} detections), latency p50 {}, p99 {}",
        stats.frames_in,
        stats.paired,
        stats.unpaired,
        stats.dropped,
        stats.skipped,
        stats.frames_out,
        stats.detections_out,
        ms(stats.latency_p50_ms),
        ms(stats.latency_p99_ms)
    ));
}

/// A stamp as `sec.nanosec`, for logs.
fn stamp(header: &Header) -> String {
    format!("{}.{:09}", header.stamp.sec, header.stamp.nanosec)
}

/// The DDS domain `ROS_DOMAIN_ID` names (0 where unset), as ROS 2 reads it.
pub fn domain_from_env() -> Result<u16> {
    match std::env::var("ROS_DOMAIN_ID") {
        Err(_) => Ok(0),
        Ok(v) if v.trim().is_empty() => Ok(0),
        Ok(v) => v
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|&d| d <= 232)
            .with_context(|| format!("ROS_DOMAIN_ID={v:?} is not a domain id from 0 to 232")),
    }
}

/// ROS 2's sensor-data QoS (`rmw_qos_profile_sensor_data`): best effort, the last 5 kept. It
/// matches reliable and best-effort publishers alike.
fn sensor_data() -> QosProfile {
    QosProfile::subscription_default().history(History::KeepLast { depth: 5 })
}

fn topic_name(topic: &str) -> Result<Name> {
    Name::parse(topic).map_err(|e| anyhow!("{topic:?} is not a ROS 2 topic name: {e:?}"))
}

fn subscribe<M: 'static + DeserializeOwned>(
    node: &mut ros2_client::Node,
    topic: &str,
    package: &str,
    message: &str,
) -> Result<Subscription<M>> {
    let qos = sensor_data();
    let t = node
        .create_topic(
            &topic_name(topic)?,
            MessageTypeName::new(package, message),
            &qos,
        )
        .map_err(|e| anyhow!("cannot create topic {topic}: {e:?}"))?;
    node.create_subscription(&t, Some(qos))
        .map_err(|e| anyhow!("cannot subscribe to {topic}: {e:?}"))
}

/// Takes what has arrived on `sub`, at most `limit` messages; a message that cannot be read
/// is logged, counted and skipped.
fn drain<M: 'static + DeserializeOwned>(
    sub: &Subscription<M>,
    topic: &str,
    limit: usize,
    counters: &Counters,
    mut each: impl FnMut(M),
) -> usize {
    let mut taken = 0;
    while taken < limit {
        match sub.take() {
            Ok(Some((message, _))) => each(message),
            Ok(None) => break,
            Err(e) => {
                say(format_args!("skipped a message on {topic}: {e}"));
                counters.add(|s| s.skipped += 1);
            }
        }
        taken += 1;
    }
    taken
}

/// Runs the node until `stop` is set, then answers the frames already paired and returns the
/// final counts. Fails only when the model cannot be loaded or DDS cannot be joined.
pub fn run(open: Open, options: Options, stop: &AtomicBool) -> Result<Stats> {
    let metrics = Metrics::default();
    let (queue, jobs) = batcher::queue(options.max_batch.max(options.queue), metrics.clone());
    let batching = Batching {
        max_batch: options.max_batch,
        max_wait: Duration::ZERO,
    };
    let (loaded_tx, loaded_rx) = oneshot::channel();
    let inference = serve::inference_thread(open, jobs, batching, metrics, loaded_tx);
    let (info, spec) = match loaded_rx.blocking_recv() {
        Ok(Ok(loaded)) => loaded,
        Ok(Err(e)) => return Err(e.context("cannot load the model")),
        Err(_) => bail!("the inference thread ended while loading"),
    };
    let top_k = options.top_k.min(info.classes.len());

    let mut participant = DomainParticipantBuilder::new(options.domain_id);
    if !options.networks.is_empty() {
        participant = participant.with_only_networks(options.networks.iter().copied());
    }
    let context = participant
        .build()
        .map_err(|e| anyhow!("{e:?}"))
        .and_then(|p| Context::from_domain_participant(p).map_err(|e| anyhow!("{e:?}")))
        .with_context(|| format!("cannot join DDS domain {}", options.domain_id))?;
    let mut node = context
        .new_node(
            NodeName::new("/", &options.node_name)
                .map_err(|e| anyhow!("{:?} is not a node name: {e:?}", options.node_name))?,
            NodeOptions::new().enable_rosout(false),
        )
        .map_err(|e| anyhow!("cannot create the node: {e:?}"))?;
    let topics = &options.topics;
    let rgb: Subscription<Image> = subscribe(&mut node, &topics.rgb, "sensor_msgs", "Image")?;
    let depth: Subscription<Image> = subscribe(&mut node, &topics.depth, "sensor_msgs", "Image")?;
    let camera_info: Subscription<CameraInfo> =
        subscribe(&mut node, &topics.camera_info, "sensor_msgs", "CameraInfo")?;
    let regions: Option<Subscription<Detection2DArray>> = topics
        .regions
        .as_deref()
        .map(|t| subscribe(&mut node, t, "vision_msgs", "Detection2DArray"))
        .transpose()?;
    let out_qos = QosProfile::publisher_default().history(History::KeepLast { depth: 10 });
    let out_topic = node
        .create_topic(
            &topic_name(&topics.detections)?,
            MessageTypeName::new("vision_msgs", "Detection2DArray"),
            &out_qos,
        )
        .map_err(|e| anyhow!("cannot create topic {}: {e:?}", topics.detections))?;
    let publisher: Publisher<Detection2DArray> =
        node.create_publisher(&out_topic, Some(out_qos))
            .map_err(|e| anyhow!("cannot publish on {}: {e:?}", topics.detections))?;

    say(format_args!(
        "ros2: node /{} on domain {}: {} + {} (+ {}{}) -> {}",
        options.node_name,
        options.domain_id,
        topics.rgb,
        topics.depth,
        topics.camera_info,
        topics
            .regions
            .as_ref()
            .map_or(String::new(), |r| format!(", regions {r}")),
        topics.detections
    ));

    let counters = Arc::new(Counters::default());
    let backlog = Arc::new(Backlog::new(options.queue));
    let (answers_tx, answers_rx) = sync_channel::<Pending>(1);
    let preparing = {
        let (backlog, counters, options) = (backlog.clone(), counters.clone(), options.clone());
        std::thread::Builder::new()
            .name("prepare".into())
            .spawn(move || {
                while let Some(ready) = backlog.pop() {
                    let pending = prepare(ready, &spec, &options, top_k, &queue, &counters);
                    if let Some(pending) = pending
                        && answers_tx.send(pending).is_err()
                    {
                        break;
                    }
                }
            })
            .context("cannot start the preparing thread")?
    };
    let publishing = {
        let (counters, every) = (counters.clone(), options.stats_every);
        let json = options.json;
        std::thread::Builder::new()
            .name("publish".into())
            .spawn(move || publish(answers_rx, &publisher, &counters, every, json))
            .context("cannot start the publishing thread")?
    };

    let slop = i64::try_from(options.slop.as_nanos()).unwrap_or(i64::MAX);
    let mut pairing: Pairing<Arrived<Image>, Arrived<Image>, Arrived<Detection2DArray>> =
        Pairing::new(options.queue, slop, regions.is_some());
    let mut intrinsics = options.intrinsics;
    let mut told_no_camera_info = false;
    while !stop.load(Ordering::SeqCst) {
        let now = Instant::now();
        let mut taken = drain(&camera_info, &topics.camera_info, 64, &counters, |info| {
            if options.intrinsics.is_some() {
                return;
            }
            match info.intrinsics() {
                Ok(k) => intrinsics = Some(k),
                Err(e) => {
                    say(format_args!(
                        "skipped camera info on {}: {e:#}",
                        topics.camera_info
                    ));
                    counters.add(|s| s.skipped += 1);
                }
            }
        });
        taken += drain(&rgb, &topics.rgb, 64, &counters, |m: Image| {
            counters.add(|s| s.frames_in += 1);
            pairing.colour(
                m.header.stamp.nanos(),
                Arrived {
                    message: m,
                    at: now,
                },
            );
        });
        taken += drain(&depth, &topics.depth, 64, &counters, |m: Image| {
            pairing.depth(
                m.header.stamp.nanos(),
                Arrived {
                    message: m,
                    at: now,
                },
            );
        });
        if let (Some(sub), Some(name)) = (&regions, &topics.regions) {
            taken += drain(sub, name, 64, &counters, |m: Detection2DArray| {
                pairing.regions(
                    m.header.stamp.nanos(),
                    Arrived {
                        message: m,
                        at: now,
                    },
                );
            });
        }
        while let Some(frame) = pairing.next_paired() {
            counters.add(|s| s.paired += 1);
            let Some(k) = intrinsics else {
                if !told_no_camera_info {
                    say(format_args!(
                        "skipping frames until camera info arrives on {} (or give --intrinsics)",
                        topics.camera_info
                    ));
                    told_no_camera_info = true;
                }
                counters.add(|s| s.skipped += 1);
                continue;
            };
            let parts = frame.colour.at.max(frame.depth.at);
            let complete = frame.regions.as_ref().map_or(parts, |r| parts.max(r.at));
            let ready = Ready {
                frame,
                intrinsics: k,
                complete,
            };
            if backlog.push(ready) {
                counters.add(|s| s.dropped += 1);
            }
        }
        let unpaired = pairing.unpaired;
        counters.add(|s| s.unpaired = unpaired);
        if taken == 0 {
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    say("ros2: stopping: answering the frames already paired");
    backlog.close();
    preparing
        .join()
        .map_err(|_| anyhow!("the preparing thread panicked"))?;
    publishing
        .join()
        .map_err(|_| anyhow!("the publishing thread panicked"))?;
    inference
        .join()
        .map_err(|_| anyhow!("the inference thread panicked"))?;
    let stats = counters.take_line();
    print_stats(&stats, options.json);
    Ok(stats)
}

/// A frame's regions in inference, and what its detections need.
struct Pending {
    header: Header,
    /// Each region classified: its box as given and its id.
    regions: Vec<(BoundingBox2D, String)>,
    /// None where no region could be classified (the array goes out empty).
    answer: Option<oneshot::Receiver<Answer>>,
    complete: Instant,
}

/// Decodes a paired frame, cuts and prepares its regions and queues them as one job; a bad
/// frame, or region, is logged and skipped.
fn prepare(
    ready: Ready,
    spec: &InputSpec,
    options: &Options,
    top_k: usize,
    queue: &Queue,
    counters: &Counters,
) -> Option<Pending> {
    let Ready {
        frame,
        intrinsics,
        complete,
    } = ready;
    let header = frame.colour.message.header.clone();
    let frame_image = match msgs::frame(&frame.colour.message, &frame.depth.message) {
        Ok(f) => f,
        Err(e) => {
            say(format_args!("skipped frame {}: {e:#}", stamp(&header)));
            counters.add(|s| s.skipped += 1);
            return None;
        }
    };
    let asked: Vec<(Result<PixelBox>, BoundingBox2D, String)> = match &frame.regions {
        Some(r) => r
            .message
            .detections
            .iter()
            .map(|d| (d.bbox.pixels(), d.bbox, d.id.clone()))
            .collect(),
        None => options
            .boxes
            .clone()
            .unwrap_or_else(|| vec![frame_image.whole()])
            .into_iter()
            .map(|b| (Ok(b), BoundingBox2D::of(b), String::new()))
            .collect(),
    };
    let skip = |i: usize, e: anyhow::Error| {
        say(format_args!(
            "frame {}: skipped region {}: {e:#}",
            stamp(&header),
            i + 1
        ));
        counters.add(|s| s.skipped += 1);
    };
    let mut boxes = Vec::with_capacity(asked.len());
    let mut named = Vec::with_capacity(asked.len());
    for (i, (pixels, bbox, id)) in asked.into_iter().enumerate() {
        match pixels {
            Ok(b) => {
                boxes.push(b);
                named.push((i, bbox, id));
            }
            Err(e) => skip(i, e),
        }
    }
    let prepared = spec
        .with_intrinsics(Some(intrinsics))
        .prepare_regions(&frame_image, &boxes);
    let mut pairs = Vec::with_capacity(prepared.len());
    let mut regions = Vec::with_capacity(prepared.len());
    for ((i, bbox, id), pair) in named.into_iter().zip(prepared) {
        match pair {
            Ok((_, p)) => {
                pairs.push(p);
                regions.push((bbox, id));
            }
            Err(e) => skip(i, e),
        }
    }
    let answer = if pairs.is_empty() {
        None
    } else {
        let (reply, receiver) = oneshot::channel();
        if let Err(e) = queue.submit_waiting(Job::new(pairs, top_k, reply)) {
            say(format_args!("skipped frame {}: {e}", stamp(&header)));
            return None;
        }
        Some(receiver)
    };
    Some(Pending {
        header,
        regions,
        answer,
        complete,
    })
}

/// Publishes each frame's detections as its answer arrives, in order.
fn publish(
    pending: Receiver<Pending>,
    publisher: &Publisher<Detection2DArray>,
    counters: &Counters,
    every: Option<u64>,
    json: bool,
) {
    for p in pending {
        let predictions: Vec<Prediction> = match p.answer.map(|r| r.blocking_recv()) {
            None => Vec::new(),
            Some(Ok(Answer {
                predictions: Ok(predictions),
                ..
            })) => predictions,
            Some(Ok(Answer {
                predictions: Err(e),
                ..
            })) => {
                say(format_args!("skipped frame {}: {e}", stamp(&p.header)));
                counters.add(|s| s.skipped += 1);
                continue;
            }
            Some(Err(_)) => return,
        };
        let detections: Vec<Detection2D> = p
            .regions
            .into_iter()
            .zip(&predictions)
            .map(|((bbox, id), prediction)| Detection2D::answered(&p.header, bbox, id, prediction))
            .collect();
        let n = detections.len();
        let message = Detection2DArray {
            header: p.header,
            detections,
        };
        if let Err(e) = publisher.publish(message) {
            say(format_args!("cannot publish detections: {e:?}"));
        }
        if let Some(stats) = counters.answered(n, p.complete.elapsed(), every) {
            print_stats(&stats, json);
        }
    }
}

/// Runs the node until SIGINT or SIGTERM, as [`run`] does.
pub fn run_until_signalled(open: Open, options: Options) -> Result<Stats> {
    let stop = Arc::new(AtomicBool::new(false));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the signal handler")?;
    // The handlers are installed here, before the node starts, not when the thread first runs.
    let signals = {
        let _entered = runtime.enter();
        serve::Signals::install()?
    };
    let flag = stop.clone();
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            runtime.block_on(signals.recv());
            flag.store(true, Ordering::SeqCst);
        })
        .context("cannot start the signal handler")?;
    run(open, options, &stop)
}
