//! A convolution's three products as the layers call them: each runs by the plan the tuner
//! holds for its pass and shape on this machine ([`tune::choose`]), which [`select`] runs.

pub use super::geometry::Geometry;
pub use super::output::Epilogue;
pub use super::packing::{Packs, Weight};
use super::plan::Pass;
use super::select;
use super::tune;

/// `y = conv(x, w)`, then `epilogue`: `[batch, out_channels, out_h, out_w]`.
pub fn forward(x: &[f32], w: Weight, g: &Geometry, epilogue: Option<Epilogue>) -> Vec<f32> {
    tune::choose(Pass::Forward, g, |plan| {
        select::forward_by(plan, x, w, g, epilogue)
    })
}

/// The gradient of the loss with respect to `x`, from `dy` (the output's gradient).
pub fn input_grad(dy: &[f32], w: &[f32], g: &Geometry) -> Vec<f32> {
    tune::choose(Pass::InputGrad, g, |plan| {
        select::input_grad_by(plan, dy, w, g)
    })
}

/// The gradient of the loss with respect to `w`: `[out_channels, channels, kh, kw]`.
pub fn weight_grad(x: &[f32], dy: &[f32], g: &Geometry) -> Vec<f32> {
    tune::choose(Pass::WeightGrad, g, |plan| {
        select::weight_grad_by(plan, x, dy, g)
    })
}
