//! A convolution's output: the buffer the threads of a plan write disjoint parts of, starting
//! unwritten, and the per-channel map (an evaluation-mode batch norm, a residual, a ReLU)
//! applied to each part while it is still in cache.

use std::marker::PhantomData;
use std::mem::MaybeUninit;

use super::geometry::Geometry;

/// A per-output-channel map applied to the convolution's result while it is still in cache:
/// `y · scale[o] + shift[o]` (an evaluation-mode batch norm), plus `residual` (a tensor of the
/// output's shape) where given, then `max(·, 0)` where `relu`.
#[derive(Debug, Clone, Copy)]
pub struct Epilogue<'a> {
    pub scale: &'a [f32],
    pub shift: &'a [f32],
    pub residual: Option<&'a [f32]>,
    pub relu: bool,
}

/// Checks an epilogue's sizes against `g`'s output.
pub fn check_epilogue(g: &Geometry, epilogue: &Option<Epilogue>) {
    if let Some(e) = epilogue {
        assert!(e.scale.len() == g.out_channels && e.shift.len() == g.out_channels);
        assert!(
            e.residual.is_none_or(|r| r.len() == g.output_len()),
            "conv residual size"
        );
    }
}

impl Epilogue<'_> {
    /// Maps `row`, the output channel `o` of `y` from element `start` on, in place.
    #[inline(always)]
    pub fn apply(&self, o: usize, row: &mut [f32], start: usize) {
        let len = row.len();
        self.map_each(o, start, len, row.iter_mut().map(|v| (*v, v)));
    }

    /// Writes each `(value, output)` pair's value, mapped, to its output: `len` elements of
    /// output channel `o` of `y` from element `start` on.
    #[inline(always)]
    fn map_each<'y, T: Store + 'y>(
        &self,
        o: usize,
        start: usize,
        len: usize,
        pairs: impl Iterator<Item = (f32, &'y mut T)>,
    ) {
        let (s, t) = (self.scale[o], self.shift[o]);
        match (self.residual, self.relu) {
            (None, false) => pairs.for_each(|(v, out)| out.store(v * s + t)),
            (None, true) => pairs.for_each(|(v, out)| out.store((v * s + t).max(0.0))),
            (Some(r), relu) => {
                for ((v, out), &r) in pairs.zip(&r[start..start + len]) {
                    let mapped = v * s + t + r;
                    out.store(if relu { mapped.max(0.0) } else { mapped });
                }
            }
        }
    }
}

/// An output element that a value can be written to: a float, or one not written yet.
pub trait Store: Sized {
    fn store(&mut self, value: f32);
    fn store_all(dst: &mut [Self], values: &[f32]);
}

impl Store for f32 {
    #[inline(always)]
    fn store(&mut self, value: f32) {
        *self = value;
    }

    #[inline(always)]
    fn store_all(dst: &mut [Self], values: &[f32]) {
        dst.copy_from_slice(values);
    }
}

impl Store for MaybeUninit<f32> {
    #[inline(always)]
    fn store(&mut self, value: f32) {
        self.write(value);
    }

    #[inline(always)]
    fn store_all(dst: &mut [Self], values: &[f32]) {
        dst.write_copy_of_slice(values);
    }
}

/// Writes `values`, the sums of output channel `o`, to `dst`, the elements of `y` from `start`
/// on, mapped by `epilogue` where there is one: the copy and the map in one pass.
#[inline(always)]
pub fn write_mapped<T: Store>(
    epilogue: Option<&Epilogue>,
    o: usize,
    values: &[f32],
    dst: &mut [T],
    start: usize,
) {
    match epilogue {
        Some(e) => e.map_each(
            o,
            start,
            dst.len(),
            values.iter().copied().zip(dst.iter_mut()),
        ),
        None => T::store_all(dst, values),
    }
}

/// A buffer of `len` outputs that `fill` writes, from the threads of a parallel loop, before
/// anything reads them. It starts as the allocator hands it over: zeroing it first was a pass
/// over the whole output on the calling thread while the others waited (conv1's 102 MB at
/// batch 32). In the crate's own tests it starts filled with NaN instead, so that a plan that
/// leaves an element unwritten fails the definition tests (`forward_matches_the_definition`
/// runs every plan on every shape it lists).
///
/// # Safety
/// `fill` writes every one of the `len` elements.
pub unsafe fn written_by(len: usize, fill: impl FnOnce(Shared<'_>)) -> Vec<f32> {
    let mut y = Vec::with_capacity(len);
    let buffer = &mut y.spare_capacity_mut()[..len];
    if cfg!(test) {
        buffer.fill(MaybeUninit::new(f32::NAN));
    }
    fill(Shared::new(buffer));
    // SAFETY: the capacity is `len`, and `fill` wrote every element, as the caller promises.
    unsafe { y.set_len(len) };
    y
}

/// An output buffer that the threads of a parallel loop write disjoint elements of, for as
/// long as the buffer it was made from is borrowed: each output position belongs to exactly
/// one chunk of the plan (`plans_cover_every_output_once_in_even_parts`).
#[derive(Clone, Copy)]
pub struct Shared<'a> {
    ptr: *mut MaybeUninit<f32>,
    len: usize,
    buffer: PhantomData<&'a mut [MaybeUninit<f32>]>,
}

// SAFETY: a `Shared` lives no longer than the `&mut` borrow of the buffer it was made from, and
// it writes only through `Shared::strided` and `Shared::slice_mut`, whose callers keep the
// threads to disjoint elements; moving the pointer to another thread races with nothing.
unsafe impl Send for Shared<'_> {}
// SAFETY: as for `Send`: a shared `Shared` gives out only pointers and checked slices.
unsafe impl Sync for Shared<'_> {}

impl<'a> Shared<'a> {
    pub fn new(buffer: &'a mut [MaybeUninit<f32>]) -> Self {
        Self {
            ptr: buffer.as_mut_ptr(),
            len: buffer.len(),
            buffer: PhantomData,
        }
    }

    /// The address of element `offset` for `rows` rows of `columns` elements, `stride` apart,
    /// checked to lie inside the buffer: for the matrix library to write.
    pub fn strided(self, offset: usize, rows: usize, columns: usize, stride: usize) -> *mut f32 {
        let end = offset + (rows.max(1) - 1) * stride + columns;
        assert!(
            end <= self.len,
            "rows {offset}..{end} outside a buffer of {}",
            self.len
        );
        // SAFETY: `offset ≤ end ≤ len`, so the pointer stays inside the buffer.
        unsafe { self.ptr.add(offset).cast() }
    }

    /// Elements `offset..offset + len`, to be written.
    ///
    /// # Safety
    /// No other thread may access those elements while the slice lives.
    pub unsafe fn slice_mut(self, offset: usize, len: usize) -> &'a mut [MaybeUninit<f32>] {
        let start: *mut MaybeUninit<f32> = self.strided(offset, 1, len, 0).cast();
        // SAFETY: inside the buffer (checked by `strided`), and unshared by the caller's
        // contract.
        unsafe { std::slice::from_raw_parts_mut(start, len) }
    }
}

/// The output of a convolution with nothing to multiply ([`Geometry::multiplies`]): zeros,
/// mapped by the epilogue; `None` where there is something to multiply.
pub fn empty_product(g: &Geometry, epilogue: &Option<Epilogue>) -> Option<Vec<f32>> {
    if g.multiplies() {
        return None;
    }
    let positions = g.positions();
    let mut y = vec![0.0f32; g.output_len()];
    if let Some(e) = epilogue {
        for (i, plane) in y.chunks_exact_mut(positions.max(1)).enumerate() {
            e.apply(i % g.out_channels.max(1), plane, i * positions);
        }
    }
    Some(y)
}

/// `buffer`'s first `len` elements, grown with zeros where it is shorter.
pub fn grow(buffer: &mut Vec<f32>, len: usize) -> &mut [f32] {
    if buffer.len() < len {
        buffer.resize(len, 0.0);
    }
    &mut buffer[..len]
}
