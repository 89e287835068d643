//! A convolution's weight and the packed forms its plans read it in, which a caller may keep
//! from call to call while the weight does not change (an inference weight's, read unchanged
//! pass after pass), as ONNX Runtime reorders its weights once, when a session is made.

use std::ops::Range;
use std::sync::{Arc, Mutex, PoisonError};

use rayon::prelude::*;

use super::geometry::Geometry;
use super::lanes::LANES;
use super::plan::Form;

/// A convolution's weight, `[out_channels, channels, kernel[0], kernel[1]]`, and where the
/// caller keeps the forms a plan packs it into from call to call.
#[derive(Clone, Copy)]
pub struct Weight<'a> {
    pub values: &'a [f32],
    /// The weight's packs, kept by the caller for as long as `values` stay as they are;
    /// asked for only by a plan that reads the weight packed. Without them such a plan packs
    /// it for the call.
    pub kept: Option<&'a (dyn Fn() -> Arc<Packs> + Sync)>,
}

impl<'a> Weight<'a> {
    /// A weight whose packs are not kept: each call packs what its plan reads packed.
    pub fn of(values: &'a [f32]) -> Self {
        Self { values, kept: None }
    }
}

/// The packed forms of one weight made so far, for a caller that keeps them from call to call
/// while the weight does not change: packed along output channels, and transformed for
/// Winograd's forms.
#[derive(Default)]
pub struct Packs {
    along_channels: Mutex<Vec<Arc<Packed>>>,
    transformed: Mutex<Vec<(Form, Arc<Vec<f32>>)>>,
    transformed_along_channels: Mutex<Vec<(Form, Arc<Vec<Packed>>)>>,
}

impl Packs {
    /// `w` (`g`'s weight, the one these packs are kept for) packed for tiles of `vectors`
    /// vectors along output channels: packed at the first call, kept for the later ones.
    pub fn along_channels(&self, w: &[f32], g: &Geometry, vectors: usize) -> Arc<Packed> {
        find_or_make(
            &self.along_channels,
            |p| p.fits(g, vectors),
            || Arc::new(Packed::new(w, g, vectors)),
        )
    }

    /// The weight in `form`'s transform, made by `transform` at the first call, kept for the
    /// later ones.
    pub fn transformed(&self, form: Form, transform: impl FnOnce() -> Vec<f32>) -> Arc<Vec<f32>> {
        find_or_make_for(&self.transformed, form, transform)
    }

    /// The weight in `form`'s transform packed along output channels, one packed matrix a
    /// position ξ, made by `pack` at the first call, kept for the later ones.
    pub fn transformed_along_channels(
        &self,
        form: Form,
        pack: impl FnOnce() -> Vec<Packed>,
    ) -> Arc<Vec<Packed>> {
        find_or_make_for(&self.transformed_along_channels, form, pack)
    }

    /// How many forms are kept: packed along output channels, transformed, and transformed
    /// and packed along output channels.
    #[cfg(test)]
    pub(super) fn counts(&self) -> (usize, usize, usize) {
        (
            lock(&self.along_channels).len(),
            lock(&self.transformed).len(),
            lock(&self.transformed_along_channels).len(),
        )
    }
}

/// [`find_or_make`] over entries kept one a Winograd form: `form`'s, else `make`'s.
fn find_or_make_for<T>(
    held: &Mutex<Vec<(Form, Arc<T>)>>,
    form: Form,
    make: impl FnOnce() -> T,
) -> Arc<T> {
    let (_, kept) = find_or_make(held, |(f, _)| *f == form, || (form, Arc::new(make())));
    kept
}

/// The entry of `held` that `is` picks, else `make`'s, kept. Made with the lock released: a
/// packing's parallel loop may take up another convolution that asks for the same weight's
/// packs (two streams' copies of one weight, as the tuner runs them). Two made at once keep
/// the first.
fn find_or_make<E: Clone>(
    held: &Mutex<Vec<E>>,
    is: impl Fn(&E) -> bool,
    make: impl FnOnce() -> E,
) -> E {
    if let Some(e) = lock(held).iter().find(|e| is(e)) {
        return e.clone();
    }
    let made = make();
    let mut held = lock(held);
    if let Some(e) = held.iter().find(|e| is(e)) {
        return e.clone();
    }
    held.push(made.clone());
    made
}

/// The kept forms, also after a panic elsewhere (each push is whole).
fn lock<T>(held: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    held.lock().unwrap_or_else(PoisonError::into_inner)
}

/// A weight packed for tiles along `vectors` vectors of output channels: block by block
/// of `16 · vectors` output channels, for each im2col row, the block's weights of it, zeros
/// past the last output channel.
pub struct Packed {
    vectors: usize,
    patch: usize,
    out_channels: usize,
    values: Vec<[f32; LANES]>,
}

impl Packed {
    /// `w` (`[out_channels, patch]`, as `g` has it) packed for tiles of `vectors` vectors.
    pub fn new(w: &[f32], g: &Geometry, vectors: usize) -> Self {
        g.check_weight(w);
        let patch = g.patch_len();
        let block = LANES * vectors;
        let mut values = vec![[0.0; LANES]; g.out_channels.div_ceil(block) * patch * vectors];
        values
            .par_chunks_mut((patch * vectors).max(1))
            .enumerate()
            .for_each(|(b, packed)| {
                for v in 0..vectors {
                    let first = b * block + v * LANES;
                    // A vector's rows side by side, read element by element into its lanes.
                    let rows: [&[f32]; LANES] = std::array::from_fn(|lane| {
                        let o = first + lane;
                        if o < g.out_channels {
                            &w[o * patch..][..patch]
                        } else {
                            &[]
                        }
                    });
                    let dst = packed[v..].iter_mut().step_by(vectors);
                    dst.enumerate().for_each(|(e, d)| {
                        *d = std::array::from_fn(|lane| rows[lane].get(e).copied().unwrap_or(0.0))
                    });
                }
            });
        Self {
            vectors,
            patch,
            out_channels: g.out_channels,
            values,
        }
    }

    /// Whether it is `g`'s weight packed for tiles of `vectors` vectors.
    pub fn fits(&self, g: &Geometry, vectors: usize) -> bool {
        (self.vectors, self.patch, self.out_channels) == (vectors, g.patch_len(), g.out_channels)
    }

    /// Im2col rows a block of output channels (the patch).
    pub fn patch_len(&self) -> usize {
        self.patch
    }

    /// The im2col rows `k` of the block of output channels from `o` on (a multiple of the
    /// block): `vectors` vectors a row.
    pub fn rows(&self, o: usize, k: Range<usize>) -> &[[f32; LANES]] {
        let block = o / (LANES * self.vectors);
        let at = (block * self.patch + k.start) * self.vectors;
        &self.values[at..][..k.len() * self.vectors]
    }
}
