//! What `predict` is asked about: one pair, every pair in a folder, or the pairs of a list.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

use crate::data::dataset::Location;

/// One image pair to classify.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    pub rgb: Option<PathBuf>,
    pub depth: Option<DepthInput>,
}

impl Pair {
    /// The files of the pair, for messages and output.
    pub fn describe(&self) -> (Option<&Path>, Option<&Path>) {
        let depth = self.depth.as_ref().map(|d| match d {
            DepthInput::Encoded(p) => p.as_path(),
            DepthInput::Raw { depth, .. } => depth.as_path(),
        });
        (self.rgb.as_deref(), depth)
    }
}

/// The depth side of a pair.
#[derive(Debug, Clone, PartialEq)]
pub enum DepthInput {
    /// An already encoded image (surface normals, or jet).
    Encoded(PathBuf),
    /// A raw 16-bit millimetre depth crop, and where the crop sits in the frame.
    Raw {
        depth: PathBuf,
        loc: Option<Location>,
    },
}

impl DepthInput {
    /// A raw depth crop located by `--loc x,y`, or by the `_loc.txt` beside a
    /// `_depthcrop.png` when there is one.
    pub fn raw(depth: &Path, loc: Option<&str>) -> Result<Self> {
        let loc = match loc {
            Some(text) => {
                let (x, y) = text
                    .split_once(',')
                    .and_then(|(x, y)| Some((x.trim().parse().ok()?, y.trim().parse().ok()?)))
                    .with_context(|| {
                        format!(
                            "--loc expects x,y (the crop's 1-based top-left corner), got {text:?}"
                        )
                    })?;
                Some(Location::Corner(x, y))
            }
            None => {
                let name = depth.file_name().and_then(|n| n.to_str()).unwrap_or("");
                name.strip_suffix("_depthcrop.png")
                    .map(|stem| depth.with_file_name(format!("{stem}_loc.txt")))
                    .filter(|p| p.is_file())
                    .map(Location::File)
            }
        };
        Ok(DepthInput::Raw {
            depth: depth.to_path_buf(),
            loc,
        })
    }

    /// A depth file whose kind is read from the file itself: single-channel 16-bit is raw
    /// depth (located as [`DepthInput::raw`] does), anything else an encoded image. A file
    /// whose header cannot be read is taken as encoded: reading it then names the problem.
    pub fn detect(path: &Path, loc: Option<&str>) -> Result<Self> {
        let color = image::ImageReader::open(path)
            .ok()
            .and_then(|r| r.with_guessed_format().ok())
            .and_then(|r| r.into_decoder().ok())
            .map(|d| image::ImageDecoder::color_type(&d));
        if color == Some(image::ColorType::L16) {
            Self::raw(path, loc)
        } else if loc.is_some() {
            bail!(
                "{} is an encoded depth image: a crop location applies only to raw 16-bit depth",
                path.display()
            )
        } else {
            Ok(DepthInput::Encoded(path.to_path_buf()))
        }
    }
}

/// The pairs in a folder (searched recursively, in path order): Washington RGB-D crops
/// (`X_crop.png` with `X_depthcrop.png` and its `X_loc.txt`), and `X_rgb.png` with
/// `X_normals.png` or `X_depth.png`. An RGB image with no depth partner is a pair without
/// depth (enough for an RGB model; an error for the others).
pub fn pairs_in_dir(dir: &Path) -> Result<Vec<Pair>> {
    if !dir.is_dir() {
        bail!("{} is not a folder", dir.display());
    }
    let mut files = Vec::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        for entry in
            std::fs::read_dir(&d).with_context(|| format!("cannot list {}", d.display()))?
        {
            let path = entry?.path();
            if path.is_dir() {
                pending.push(path);
            } else {
                files.push(path);
            }
        }
    }
    files.sort();
    let mut pairs = Vec::new();
    for rgb in files {
        let Some(name) = rgb.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        let partners = if let Some(stem) = name.strip_suffix("_crop.png") {
            vec![format!("{stem}_depthcrop.png")]
        } else if let Some(stem) = name.strip_suffix("_rgb.png") {
            vec![format!("{stem}_normals.png"), format!("{stem}_depth.png")]
        } else {
            continue;
        };
        let depth = partners
            .iter()
            .map(|p| rgb.with_file_name(p))
            .find(|p| p.is_file())
            .map(|p| DepthInput::detect(&p, None))
            .transpose()?;
        pairs.push(Pair {
            rgb: Some(rgb),
            depth,
        });
    }
    if pairs.is_empty() {
        bail!(
            "{} holds no image pairs (expected X_crop.png + X_depthcrop.png, or X_rgb.png + X_normals.png / X_depth.png)",
            dir.display()
        );
    }
    Ok(pairs)
}

/// The pairs of a list file: one pair per line, `rgb,depth` (comma or tab separated; a third
/// field `x y` or `x;y` gives a raw crop's corner), paths relative to the list's folder; blank
/// lines, `#` comments and a header line starting with `rgb` are skipped. An empty depth field
/// is a pair without depth.
pub fn pairs_in_list(list: &Path) -> Result<Vec<Pair>> {
    let text =
        std::fs::read_to_string(list).with_context(|| format!("cannot read {}", list.display()))?;
    let base = list.parent().unwrap_or(Path::new("."));
    let mut pairs = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || (n == 0 && line.starts_with("rgb")) {
            continue;
        }
        let at = || format!("{} line {}", list.display(), n + 1);
        let fields: Vec<&str> = line
            .split(if line.contains('\t') { '\t' } else { ',' })
            .map(str::trim)
            .collect();
        if fields.is_empty() || fields.len() > 3 || fields[0].is_empty() {
            bail!("{}: expected rgb,depth[,x y], got {line:?}", at());
        }
        let loc = fields.get(2).filter(|f| !f.is_empty()).map(|f| {
            f.split([' ', ';', ','])
                .filter(|s| !s.is_empty())
                .collect::<Vec<_>>()
                .join(",")
        });
        let depth = match fields.get(1).filter(|f| !f.is_empty()) {
            Some(d) => Some(DepthInput::detect(&base.join(d), loc.as_deref()).with_context(at)?),
            None => None,
        };
        pairs.push(Pair {
            rgb: Some(base.join(fields[0])),
            depth,
        });
    }
    if pairs.is_empty() {
        bail!("{} lists no image pairs", list.display());
    }
    Ok(pairs)
}
