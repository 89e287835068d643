//! `rcfusion ros2`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;
use rcfusion::backend::BackendKind;
use rcfusion::data::depth::Intrinsics;
use rcfusion::predict::read_boxes;
use rcfusion::ros2::{self, Options, Topics};

#[derive(Args)]
pub struct Ros2Args {
    #[command(flatten)]
    model: super::ModelArgs,
    /// The colour image topic (sensor_msgs/Image: rgb8, bgr8, rgba8 or bgra8).
    #[arg(long, default_value = "/camera/color/image_raw", value_name = "TOPIC")]
    rgb_topic: String,
    /// The depth image registered to colour (sensor_msgs/Image, 16UC1 millimetres or 32FC1
    /// metres, the colour image's size).
    #[arg(
        long,
        default_value = "/camera/aligned_depth_to_color/image_raw",
        value_name = "TOPIC"
    )]
    depth_topic: String,
    /// The colour camera's sensor_msgs/CameraInfo: raw depth is back-projected through its k.
    #[arg(
        long,
        default_value = "/camera/color/camera_info",
        value_name = "TOPIC"
    )]
    camera_info_topic: String,
    /// An upstream detector's vision_msgs/Detection2DArray, stamped as the colour image it
    /// found its boxes in: each box is classified. Without it, --boxes or the whole frame.
    #[arg(long, value_name = "TOPIC")]
    regions_topic: Option<String>,
    /// Where the labelled vision_msgs/Detection2DArray goes, with the colour image's header:
    /// each detection has its region's box and id and the top-k classes as results.
    #[arg(long, default_value = "/rcfusion/detections", value_name = "TOPIC")]
    detections_topic: String,
    /// Without --regions-topic: the boxes classified in every frame, a JSON list of
    /// [x, y, w, h] pixel boxes (0-based top-left corner) or {"boxes": [...]}.
    #[arg(long, value_name = "JSON", conflicts_with = "regions_topic")]
    boxes: Option<PathBuf>,
    /// The colour camera's fx,fy,cx,cy in pixels, instead of its camera info.
    #[arg(long, value_name = "FX,FY,CX,CY")]
    intrinsics: Option<String>,
    /// How far apart in stamp colour, depth and regions may be and still be paired.
    #[arg(long, default_value_t = 10.0, value_name = "MS")]
    slop_ms: f64,
    /// Messages kept waiting per input topic, and paired frames waiting for the network;
    /// past it the oldest is dropped and counted.
    #[arg(long, default_value_t = 2, value_name = "N")]
    queue: usize,
    /// Classes listed per detection, most probable first.
    #[arg(long, default_value_t = 5, value_name = "N")]
    top_k: usize,
    /// The most regions in one forward pass.
    #[arg(long, default_value_t = 16, value_name = "N")]
    max_batch: usize,
    /// A stats line every N frames answered (frames in, paired, dropped, skipped,
    /// detections out, latency p50/p99); one is always printed when stopping.
    #[arg(long, value_name = "N")]
    stats: Option<u64>,
    /// Stats lines as JSON objects on stdout.
    #[arg(long)]
    json: bool,
    /// An address of this machine's interface for DDS to discover and talk on, instead of
    /// every interface (repeat for several): 127.0.0.1 keeps the node on this machine.
    #[arg(long, value_name = "ADDR")]
    dds_network: Vec<std::net::IpAddr>,
    /// The node's name.
    #[arg(long, default_value = "rcfusion", value_name = "NAME")]
    node_name: String,
    /// Backend, overriding the config's: flex, ndarray or wgpu (cuda in a build with the cuda
    /// feature).
    #[arg(long, value_enum)]
    backend: Option<BackendKind>,
}

pub fn exec(args: Ros2Args) -> Result<()> {
    for (name, value) in [
        ("--queue", args.queue),
        ("--top-k", args.top_k),
        ("--max-batch", args.max_batch),
    ] {
        if value == 0 {
            bail!("{name} must be at least 1");
        }
    }
    if args.stats == Some(0) {
        bail!("--stats must be at least 1");
    }
    let slop = Duration::try_from_secs_f64(args.slop_ms / 1000.0)
        .context("--slop-ms must be a non-negative number of milliseconds")?;
    let open = args.model.opener(args.backend)?;
    let options = Options {
        topics: Topics {
            rgb: args.rgb_topic,
            depth: args.depth_topic,
            camera_info: args.camera_info_topic,
            regions: args.regions_topic,
            detections: args.detections_topic,
        },
        node_name: args.node_name,
        domain_id: ros2::domain_from_env()?,
        networks: args.dds_network,
        boxes: args.boxes.as_deref().map(read_boxes).transpose()?,
        intrinsics: args
            .intrinsics
            .as_deref()
            .map(Intrinsics::parse)
            .transpose()?,
        slop,
        queue: args.queue,
        top_k: args.top_k,
        max_batch: args.max_batch,
        stats_every: args.stats,
        json: args.json,
    };
    ros2::run_until_signalled(open, options)?;
    Ok(())
}
