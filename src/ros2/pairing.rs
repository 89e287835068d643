//! Pairing a camera's colour and depth images, and a detector's regions, by header stamp.
//!
//! A camera driver publishes its colour and registered depth images separately, and a detector
//! publishes the regions of a colour image later still; each topic's messages wait in a
//! bounded queue until the others' come. A colour image is paired with the depth image (and
//! the regions message) whose stamp is nearest its own within the slop. Stamps on one topic
//! only grow, so a colour image becomes unpairable once a later message on another topic
//! lies beyond its slop: it is then dropped, and so is the oldest when a queue overflows.

use std::collections::VecDeque;

/// A message waiting on its topic, by stamp (nanoseconds).
struct Waiting<T> {
    stamp: i64,
    message: T,
}

/// One topic's waiting messages, oldest first, at most `capacity`.
struct Topic<T> {
    queue: VecDeque<Waiting<T>>,
    capacity: usize,
}

impl<T> Topic<T> {
    fn new(capacity: usize) -> Self {
        Topic {
            queue: VecDeque::with_capacity(capacity),
            capacity,
        }
    }

    /// Queues a message; returns how many were dropped to make room (0 or 1). A message
    /// older than the newest waiting came out of order and is placed by its stamp.
    fn push(&mut self, stamp: i64, message: T) -> usize {
        let dropped = if self.queue.len() == self.capacity {
            self.queue.pop_front();
            1
        } else {
            0
        };
        let at = self.queue.partition_point(|w| w.stamp <= stamp);
        self.queue.insert(at, Waiting { stamp, message });
        dropped
    }

    /// The waiting message nearest `stamp` within `slop`: `Ok(index)`; or `Err(true)` where
    /// none is and none can come (a later one already lies beyond the slop); `Err(false)`
    /// where one may still come.
    fn nearest(&self, stamp: i64, slop: i64) -> Result<usize, bool> {
        let best = self
            .queue
            .iter()
            .enumerate()
            .filter(|(_, w)| (w.stamp - stamp).abs() <= slop)
            .min_by_key(|(_, w)| (w.stamp - stamp).abs());
        match best {
            Some((i, _)) => Ok(i),
            None => Err(self.queue.back().is_some_and(|w| w.stamp > stamp + slop)),
        }
    }

    /// Takes message `i`, discarding those before it (nothing older can pair any more).
    fn take(&mut self, i: usize) -> T {
        self.queue.drain(..i);
        self.queue
            .pop_front()
            .expect("an index from nearest")
            .message
    }
}

/// A colour image with the depth image and regions paired to it.
pub struct Paired<C, D, R> {
    pub colour: C,
    pub depth: D,
    pub regions: Option<R>,
}

/// The pairing of three topics; the regions topic is optional.
pub struct Pairing<C, D, R> {
    colour: Topic<C>,
    depth: Topic<D>,
    regions: Option<Topic<R>>,
    slop: i64,
    /// Colour images that will never be paired: overflowed, or left without a partner.
    pub unpaired: u64,
}

impl<C, D, R> Pairing<C, D, R> {
    /// Queues of `capacity` messages per topic, pairing within `slop` nanoseconds.
    pub fn new(capacity: usize, slop: i64, with_regions: bool) -> Self {
        let capacity = capacity.max(1);
        Pairing {
            colour: Topic::new(capacity),
            depth: Topic::new(capacity),
            regions: with_regions.then(|| Topic::new(capacity)),
            slop,
            unpaired: 0,
        }
    }

    pub fn colour(&mut self, stamp: i64, message: C) {
        self.unpaired += self.colour.push(stamp, message) as u64;
    }

    pub fn depth(&mut self, stamp: i64, message: D) {
        self.depth.push(stamp, message);
    }

    pub fn regions(&mut self, stamp: i64, message: R) {
        if let Some(regions) = &mut self.regions {
            regions.push(stamp, message);
        }
    }

    /// The next paired frame, oldest first, where one is complete; colour images that can
    /// no longer be paired are dropped on the way and counted.
    pub fn next_paired(&mut self) -> Option<Paired<C, D, R>> {
        loop {
            let stamp = self.colour.queue.front()?.stamp;
            let depth = self.depth.nearest(stamp, self.slop);
            let regions = match &self.regions {
                Some(topic) => topic.nearest(stamp, self.slop).map(Some),
                None => Ok(None),
            };
            match (depth, regions) {
                (Ok(d), Ok(r)) => {
                    let colour = self.colour.take(0);
                    let depth = self.depth.take(d);
                    let regions = r.map(|r| {
                        self.regions
                            .as_mut()
                            .expect("regions are paired only with a regions topic")
                            .take(r)
                    });
                    return Some(Paired {
                        colour,
                        depth,
                        regions,
                    });
                }
                (Err(true), _) | (_, Err(true)) => {
                    self.colour.queue.pop_front();
                    self.unpaired += 1;
                }
                _ => return None,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: i64 = 1_000_000;

    fn stamps(p: Option<Paired<i64, i64, i64>>) -> Option<(i64, i64, Option<i64>)> {
        p.map(|p| (p.colour, p.depth, p.regions))
    }

    #[test]
    fn colour_pairs_with_the_nearest_depth_within_the_slop_in_either_order() {
        let mut p: Pairing<i64, i64, i64> = Pairing::new(4, 10 * MS, false);
        p.depth(95 * MS, 95);
        p.depth(103 * MS, 103);
        assert!(p.next_paired().is_none());
        p.colour(100 * MS, 100);
        assert_eq!(stamps(p.next_paired()), Some((100, 103, None)));
        // Colour first, depth later.
        p.colour(200 * MS, 200);
        assert!(p.next_paired().is_none());
        p.depth(198 * MS, 198);
        assert_eq!(stamps(p.next_paired()), Some((200, 198, None)));
        assert_eq!(p.unpaired, 0);
    }

    #[test]
    fn a_colour_image_left_without_depth_is_dropped_once_later_depth_passes_it() {
        let mut p: Pairing<i64, i64, i64> = Pairing::new(4, 5 * MS, true);
        p.colour(100 * MS, 100);
        p.colour(200 * MS, 200);
        p.regions(100 * MS, 1);
        p.regions(200 * MS, 2);
        // Depth for 100 never came: the one at 200 shows it will not.
        p.depth(200 * MS, 200);
        assert_eq!(stamps(p.next_paired()), Some((200, 200, Some(2))));
        assert_eq!(p.unpaired, 1);
        assert!(p.next_paired().is_none());
        // A colour image waits for its regions while they may still come.
        p.colour(300 * MS, 300);
        p.depth(300 * MS, 300);
        assert!(p.next_paired().is_none());
        p.regions(300 * MS, 3);
        assert_eq!(stamps(p.next_paired()), Some((300, 300, Some(3))));
    }

    #[test]
    fn a_burst_keeps_only_the_newest_of_each_queue_and_counts_the_rest() {
        let mut p: Pairing<i64, i64, i64> = Pairing::new(3, MS, false);
        for t in 0..10 {
            p.colour(t * 100 * MS, t);
        }
        assert_eq!(p.unpaired, 7);
        for t in 0..10 {
            p.depth(t * 100 * MS, t);
        }
        let mut paired = Vec::new();
        while let Some(f) = p.next_paired() {
            paired.push(f.colour);
        }
        assert_eq!(paired, vec![7, 8, 9]);
        assert_eq!(p.unpaired, 7);
    }
}
