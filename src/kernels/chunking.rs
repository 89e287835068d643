//! How a convolution's output columns (image, output position) are cut into chunks for the
//! threads: several whole images a chunk where the maps are small, bands of output rows of
//! one image where they are large, so that every matrix product is wide.

use std::ops::Range;

/// Output columns handled by one matrix product: `images` whole images from `image`, or the
/// output rows `rows` of the single image `image`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Chunk {
    pub image: usize,
    pub images: usize,
    pub rows: Range<usize>,
}

impl Chunk {
    pub fn columns(&self, out_width: usize) -> usize {
        self.images * self.rows.len() * out_width
    }
}

/// How the output columns are cut: units of whole images (what the input gradient may write
/// without overlapping another unit), each a list of chunks.
pub type Chunking = Vec<Unit>;

#[derive(Debug, Clone)]
pub struct Unit {
    pub images: Range<usize>,
    pub chunks: Vec<Chunk>,
}

/// `0..n` in `parts` consecutive ranges whose lengths differ by at most one.
pub fn even_split(n: usize, parts: usize) -> impl Iterator<Item = Range<usize>> {
    (0..parts).map(move |i| i * n / parts..(i + 1) * n / parts)
}

/// `batch` images of `rows` rows of `row_len` columns each, cut into chunks of about `target`
/// columns for `threads` threads: several whole images per chunk where an image is smaller
/// than the target, else bands of rows of one image.
pub fn chunking(
    batch: usize,
    rows: usize,
    row_len: usize,
    target: usize,
    threads: usize,
) -> Chunking {
    let positions = rows * row_len;
    if positions <= target && batch >= threads.max(2) {
        // Several whole images per chunk, in a multiple of the thread count of chunks of
        // near-equal size (equal counts of equal chunks keep both threads busy to the end).
        let wanted = (batch * positions).div_ceil(target).max(threads);
        let per = batch.div_ceil(wanted.min(batch));
        let chunks = (batch.div_ceil(per).div_ceil(threads) * threads).min(batch);
        return even_split(batch, chunks)
            .map(|images| Unit {
                chunks: vec![Chunk {
                    image: images.start,
                    images: images.len(),
                    rows: 0..rows,
                }],
                images,
            })
            .collect();
    }
    // Near-equal bands of rows of one image; small batches cut finer so every thread has work.
    let mut bands = rows.div_ceil((target / row_len.max(1)).clamp(1, rows.max(1)));
    if batch < threads {
        bands = bands.max(threads.div_ceil(batch)).min(rows);
    }
    (0..batch)
        .map(|image| Unit {
            images: image..image + 1,
            chunks: even_split(rows, bands)
                .map(|rows| Chunk {
                    image,
                    images: 1,
                    rows,
                })
                .collect(),
        })
        .collect()
}

pub fn all_chunks(plan: &Chunking) -> Vec<&Chunk> {
    plan.iter().flat_map(|u| &u.chunks).collect()
}
