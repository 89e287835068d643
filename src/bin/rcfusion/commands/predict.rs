//! `rcfusion predict`.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use rcfusion::backend::{self, BackendKind};
use rcfusion::data::depth::Intrinsics;
use rcfusion::predict::{
    DepthInput, Frame, Pair, Predictor, pairs_in_dir, pairs_in_list, print_boxes, print_many,
    print_one, read_boxes,
};
use rcfusion::progress;

#[derive(Args)]
pub struct PredictArgs {
    #[command(flatten)]
    model: super::ModelArgs,
    /// The RGB image (any size; squared and resized as the checkpoint's preprocessing did).
    #[arg(long, value_name = "PNG")]
    rgb: Option<PathBuf>,
    /// The surface-normal image of the same crop.
    #[arg(long, value_name = "PNG", conflicts_with = "depth")]
    normals: Option<PathBuf>,
    /// Or the raw 16-bit millimetre depth crop: encoded, squared and resized as `preprocess`
    /// does, with the checkpoint's settings.
    #[arg(long, value_name = "PNG")]
    depth: Option<PathBuf>,
    /// With --depth: the crop's 1-based top-left corner x,y in the full frame (default: the
    /// _loc.txt beside a _depthcrop.png).
    #[arg(long, value_name = "X,Y", requires = "depth")]
    loc: Option<String>,
    /// Raw depth's camera: the full frame's focal lengths and principal point, in pixels
    /// (default: the checkpoint's [data] fx, fy, cx, cy).
    #[arg(long, value_name = "FX,FY,CX,CY", conflicts_with = "normals")]
    intrinsics: Option<String>,
    /// Or every pair in a folder (recursively): X_crop.png + X_depthcrop.png (+ X_loc.txt),
    /// or X_rgb.png + X_normals.png / X_depth.png. 16-bit depth is taken as raw.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["rgb", "normals", "depth", "list"])]
    input_dir: Option<PathBuf>,
    /// Or the pairs of a list file: one `rgb,depth[,x y]` line per pair, paths relative to
    /// the list (tab-separated works too).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["rgb", "normals", "depth"])]
    list: Option<PathBuf>,
    /// Or a full colour frame (PNG), with --frame-depth and --boxes: each box is cut from
    /// both frames and classified, its place in the frame located as a crop's _loc.txt does.
    #[arg(long, value_name = "PNG", requires = "frame_depth",
          conflicts_with_all = ["rgb", "normals", "depth", "loc", "input_dir", "list"])]
    frame_rgb: Option<PathBuf>,
    /// The raw 16-bit millimetre depth frame registered to --frame-rgb (the same size).
    #[arg(long, value_name = "PNG", requires = "frame_rgb")]
    frame_depth: Option<PathBuf>,
    /// With --frame-rgb: the boxes, a JSON list of [x, y, w, h] pixel boxes (0-based top-left
    /// corner) or {"boxes": [...]}; one answer per box, in order. A box reaching past the
    /// frame is clipped to it, and the answer says so. Default: the whole frame.
    #[arg(long, value_name = "JSON", requires = "frame_rgb")]
    boxes: Option<PathBuf>,
    /// Pairs (or boxes) per forward pass with --input-dir / --list / --boxes.
    #[arg(long, default_value_t = 16, value_name = "N")]
    batch: usize,
    /// How many of the most probable classes to list.
    #[arg(long, default_value_t = 5, value_name = "N")]
    top_k: usize,
    /// Print JSON: {"top": [{"label", "probability"}], "probabilities": [...]}; with
    /// --input-dir / --list one line per pair, with "rgb" and "depth" (or "error"); with
    /// --boxes one line per box, with "box" (as asked), "region" (the part inside the frame,
    /// classified) and "clipped" (or "error").
    #[arg(long)]
    json: bool,
    /// Backend, overriding the config's: flex, ndarray or wgpu.
    #[arg(long, value_enum)]
    backend: Option<BackendKind>,
}

pub fn exec(args: PredictArgs) -> Result<()> {
    let config = args.model.config()?;
    let kind = args
        .backend
        .or(config.as_ref().map(|c| c.backend))
        .unwrap_or_default();
    let predictor = Predictor::open(
        &args.model.checkpoint,
        config.as_ref().map(super::state_dict_settings),
        args.model.classes.as_deref(),
        backend::open(backend::DeviceSpec::of(kind))?,
    )?
    .with_intrinsics(
        args.intrinsics
            .as_deref()
            .map(Intrinsics::parse)
            .transpose()?,
    );
    if let (Some(rgb), Some(depth)) = (&args.frame_rgb, &args.frame_depth) {
        let frame = Frame::read(rgb, depth)?;
        let boxes = match &args.boxes {
            Some(path) => read_boxes(path)?,
            None => vec![frame.whole()],
        };
        let job = progress::Job::new("predict", boxes.len() as u64, "boxes");
        let answers = predictor.predict_regions(&frame, &boxes, args.top_k, args.batch, &job);
        job.finish();
        let failed = print_boxes(&boxes, answers, args.json)?;
        if failed > 0 {
            bail!("{failed} of {} boxes could not be predicted", boxes.len());
        }
        return Ok(());
    }
    let pairs = match (&args.input_dir, &args.list) {
        (Some(dir), _) => pairs_in_dir(dir)?,
        (None, Some(list)) => pairs_in_list(list)?,
        (None, None) => {
            let depth = match (&args.depth, &args.normals) {
                (Some(d), _) => Some(DepthInput::raw(d, args.loc.as_deref())?),
                (None, Some(n)) => Some(DepthInput::Encoded(n.clone())),
                (None, None) => None,
            };
            let pair = Pair {
                rgb: args.rgb.clone(),
                depth,
            };
            return print_one(&predictor.predict(&pair, args.top_k)?, args.json);
        }
    };
    let job = progress::Job::new("predict", pairs.len() as u64, "pairs");
    let answers = predictor.predict_many(&pairs, args.top_k, args.batch, &job);
    job.finish();
    let failed = print_many(&pairs, answers, args.json)?;
    if failed > 0 {
        bail!("{failed} of {} pairs could not be predicted", pairs.len());
    }
    Ok(())
}
