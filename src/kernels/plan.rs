//! How one convolution runs, as data: which of its three products, which algorithm, and how
//! that algorithm cuts the work. Each algorithm's module says when its plans fit, which is its
//! default and which it offers the tuner; [`super::select`] asks them all.

use serde::{Deserialize, Serialize};

/// Which of a convolution's three products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Pass {
    Forward,
    InputGrad,
    WeightGrad,
}

impl Pass {
    pub const ALL: [Pass; 3] = [Pass::Forward, Pass::InputGrad, Pass::WeightGrad];

    /// 0, 1 and 2, in the order above.
    pub fn index(self) -> usize {
        self as usize
    }
}

/// How one convolution runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(tag = "algorithm", rename_all = "kebab-case")]
pub enum Plan {
    Im2col(Im2col),
    Winograd(Tiling),
    Dots(Dots),
    Direct(Direct),
}

impl Plan {
    /// Whether it reads the weight packed or transformed (Winograd's forward), so that a
    /// caller keeping the weight's packs has them made at its first call.
    pub fn reads_packed_weight(&self) -> bool {
        match self {
            Plan::Direct(d) => d.along == Along::Channels,
            Plan::Winograd(_) => true,
            Plan::Im2col(_) | Plan::Dots(_) => false,
        }
    }
}

/// How an im2col convolution's work is cut: about `columns` output columns per chunk,
/// `block_rows` im2col rows per block, and (forward only) the output channels in `out_blocks`
/// groups, each its own task, so that a batch of one image still gives every thread a share
/// of a deep layer's few columns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Im2col {
    pub columns: usize,
    pub block_rows: usize,
    pub out_blocks: usize,
}

/// Which Winograd form: the side of the block of outputs a tile gives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Form {
    /// F(2×2, 3×3): 4×4 tiles.
    #[serde(rename = "2x2")]
    F2x2,
    /// F(4×4, 3×3): 6×6 tiles.
    #[serde(rename = "4x4")]
    F4x4,
}

impl Form {
    pub const ALL: [Form; 2] = [Form::F2x2, Form::F4x4];

    /// Outputs along a side of a tile's block.
    pub const fn block(self) -> usize {
        match self {
            Form::F2x2 => 2,
            Form::F4x4 => 4,
        }
    }

    /// Positions ξ of a transformed tile: the matrix products a chunk runs.
    pub const fn positions(self) -> usize {
        (self.block() + 2).pow(2)
    }
}

impl std::fmt::Display for Form {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let m = self.block();
        write!(f, "F({m}×{m}, 3×3)")
    }
}

/// How Winograd's tiles are cut: the form, about `tiles` tiles per chunk, `channels` input
/// channels per block of the transformed input, and how each position's product is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Tiling {
    pub form: Form,
    pub tiles: usize,
    pub channels: usize,
    pub product: Product,
}

/// How each of Winograd's `M[ξ] = U[ξ] · V[ξ]` is taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Product {
    /// By the matrix library, block by block of `channels` input channels.
    Gemm,
    /// In register tiles of a few tiles × 16 output channels over every input channel at
    /// once (`channels` is all of them), `U[ξ]` packed along output channels; for an image
    /// with fewer chunks than threads, the output channels are cut into bands instead of the
    /// tiles, so that each band of `U` is read once a call.
    AlongChannels,
}

/// How dot products cut the work: `rows` output channels per task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Dots {
    pub rows: usize,
}

/// How a direct convolution cuts the work: register tiles of `rows` output channels ×
/// `vectors` vectors of positions (or, along output channels, `rows` positions × `vectors`
/// vectors of output channels), and `channels` input channels multiplied per pass over an
/// image's outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Direct {
    pub rows: usize,
    pub vectors: usize,
    pub channels: usize,
    /// What a vector's 16 lanes hold (plans cached before there was a choice hold positions).
    #[serde(default)]
    pub along: Along,
}

/// What the lanes of a direct convolution's vectors run along.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Along {
    /// 16 neighbouring positions, each weight element broadcast to them.
    #[default]
    Positions,
    /// 16 output channels, each input element broadcast to them.
    Channels,
}

impl std::fmt::Display for Plan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Plan::Im2col(c) => {
                write!(f, "im2col {} cols × {} rows", c.columns, c.block_rows)?;
                if c.out_blocks > 1 {
                    write!(f, " × {} output groups", c.out_blocks)?;
                }
                Ok(())
            }
            Plan::Winograd(t) => match t.product {
                Product::Gemm => write!(
                    f,
                    "winograd {} {} tiles × {} channels",
                    t.form, t.tiles, t.channels
                ),
                Product::AlongChannels => write!(
                    f,
                    "winograd {} {} tiles along output channels",
                    t.form, t.tiles
                ),
            },
            Plan::Dots(d) => write!(f, "dot products, {} output channels a task", d.rows),
            Plan::Direct(d) => match d.along {
                Along::Positions => write!(
                    f,
                    "direct {}×{} tiles × {} channels",
                    d.rows,
                    d.vectors * 16,
                    d.channels
                ),
                Along::Channels => write!(
                    f,
                    "direct {}×{} tiles along output channels × {} channels",
                    d.vectors * 16,
                    d.rows,
                    d.channels
                ),
            },
        }
    }
}
