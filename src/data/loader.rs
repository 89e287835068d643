//! Batches of (RGB, normals, label) tensors from a processed set, decoded and augmented on
//! worker threads ahead of the consumer, with a bounded number of batches in flight.

use std::path::Path;
use std::sync::mpsc::{Receiver, sync_channel};
use std::thread::JoinHandle;

use anyhow::{Context, Result, anyhow};
use burn::tensor::{Device, Int, Tensor, TensorData};
use image::RgbImage;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use super::augment::Augment;
use super::image::{batch, normalised_chw};
use super::processed::{ProcessedSet, Sample};

/// How to iterate.
#[derive(Debug, Clone)]
pub struct LoaderOptions {
    pub batch_size: usize,
    pub shuffle: bool,
    pub augment: Option<Augment>,
    pub seed: u64,
    /// Batches decoded ahead of the consumer (memory bound).
    pub prefetch: usize,
}

/// A decoded batch, still on the host.
struct HostBatch {
    rgb: Vec<Vec<f32>>,
    normals: Vec<Vec<f32>>,
    labels: Vec<i64>,
    indices: Vec<usize>,
}

/// A batch on the device.
#[derive(Clone)]
pub struct Batch {
    pub rgb: Tensor<4>,
    pub normals: Tensor<4>,
    pub labels: Tensor<1, Int>,
    /// Indices into the processed set's samples.
    pub indices: Vec<usize>,
}

/// Iterates batches of one pass (epoch); decoding runs on a producer thread using rayon.
pub struct Loader {
    receiver: Receiver<Result<HostBatch>>,
    worker: Option<JoinHandle<()>>,
    size: usize,
    device: Device,
}

fn load_pair(dir: &Path, s: &Sample) -> Result<(RgbImage, RgbImage)> {
    let read = |rel: &str| -> Result<RgbImage> {
        let p = dir.join(rel);
        Ok(image::open(&p)
            .with_context(|| format!("cannot read {}", p.display()))?
            .to_rgb8())
    };
    Ok((read(&s.rgb)?, read(&s.normals)?))
}

impl Loader {
    /// One pass over `indices` of `set`; `epoch` varies the shuffle and the augmentation.
    pub fn new(
        set: &ProcessedSet,
        indices: &[usize],
        options: &LoaderOptions,
        epoch: u64,
        device: &Device,
    ) -> Self {
        Self::from_batch(set, indices, options, epoch, 0, device)
    }

    /// The pass [`Loader::new`] makes, from its batch `first` on: the batches before it are
    /// neither read nor drawn, and the ones after are those of the whole pass.
    pub fn from_batch(
        set: &ProcessedSet,
        indices: &[usize],
        options: &LoaderOptions,
        epoch: u64,
        first: usize,
        device: &Device,
    ) -> Self {
        let mut order = indices.to_vec();
        let epoch_seed = options.seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        if options.shuffle {
            order.shuffle(&mut ChaCha8Rng::seed_from_u64(epoch_seed));
        }
        let batch_size = options.batch_size.max(1);
        order.drain(..(first * batch_size).min(order.len()));
        let (sender, receiver) = sync_channel(options.prefetch.max(1));
        let dir = set.dir.clone();
        let samples: Vec<Sample> = order.iter().map(|&i| set.samples[i].clone()).collect();
        let size = set.settings.image_size;
        let encoding = set.settings.depth_encoding;
        let augment = options.augment.clone();
        let worker = std::thread::spawn(move || {
            for (chunk_samples, chunk_order) in
                samples.chunks(batch_size).zip(order.chunks(batch_size))
            {
                let decoded: Result<Vec<(Vec<f32>, Vec<f32>)>> = chunk_samples
                    .par_iter()
                    .zip(chunk_order)
                    .map(|(s, &index)| {
                        let (mut rgb, mut normals) = load_pair(&dir, s)?;
                        if let Some(aug) = &augment {
                            // Drawn from the sample and the epoch alone: thread-independent.
                            let mut rng = ChaCha8Rng::seed_from_u64(
                                epoch_seed ^ (index as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9),
                            );
                            (rgb, normals) = aug.pair(&mut rng, &rgb, &normals, encoding);
                        }
                        Ok((normalised_chw(&rgb, size), normalised_chw(&normals, size)))
                    })
                    .collect();
                let message = decoded.map(|pairs| {
                    let (rgb, normals) = pairs.into_iter().unzip();
                    HostBatch {
                        rgb,
                        normals,
                        labels: chunk_samples.iter().map(|s| s.label as i64).collect(),
                        indices: chunk_order.to_vec(),
                    }
                });
                if sender.send(message).is_err() {
                    return; // the consumer is gone
                }
            }
        });
        Self {
            receiver,
            worker: Some(worker),
            size,
            device: device.clone(),
        }
    }
}

/// Waits for a finished worker thread; a panic in it is an error that says so.
fn ended(worker: JoinHandle<()>) -> Result<()> {
    worker.join().map_err(|panic| {
        let why = panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "no message".into());
        anyhow!("the loader's decoding thread panicked ({why}); the pass is incomplete")
    })
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Self::Item> {
        let message = match self.receiver.recv() {
            Ok(m) => m,
            // The worker is done: at the end of the pass, or because it panicked, which must
            // not pass for a short epoch.
            Err(_) => return self.worker.take().and_then(|w| ended(w).err().map(Err)),
        };
        Some(message.map(|b| {
            let n = b.labels.len();
            Batch {
                rgb: batch(&b.rgb, self.size, &self.device),
                normals: batch(&b.normals, self.size, &self.device),
                labels: Tensor::from_data(TensorData::new(b.labels, [n]), &self.device),
                indices: b.indices,
            }
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panicking_worker_ends_the_pass_with_an_error_not_a_short_epoch() {
        let quiet = std::panic::take_hook();
        std::panic::set_hook(Box::new(|_| {}));
        let worker = std::thread::spawn(|| panic!("bad pixels"));
        let err = ended(worker).unwrap_err();
        std::panic::set_hook(quiet);
        assert!(err.to_string().contains("bad pixels"), "{err}");
        ended(std::thread::spawn(|| ())).unwrap();
    }
}
