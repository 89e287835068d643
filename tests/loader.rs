//! The loader over a processed synthetic set: subsets, seeding, and feeding the network.

use burn::tensor::Tensor;
use rcfusion::backend;
use rcfusion::backend::BackendKind;
use rcfusion::config::Config;
use rcfusion::data::augment::Augment;
use rcfusion::data::loader::{Loader, LoaderOptions};
use rcfusion::data::preprocess::{self, Options};
use rcfusion::data::processed::{ProcessedSet, Subset};
use rcfusion::data::synth::{SynthSpec, generate};
use rcfusion::model::ModelConfig;
use rcfusion::model::NetworkConfig;

fn processed(dir: &std::path::Path, instances: usize) -> ProcessedSet {
    let spec = SynthSpec {
        categories: 4,
        instances,
        frames: 4,
        seed: 5,
        ..SynthSpec::default()
    };
    generate(&dir.join("raw"), &spec).unwrap();
    std::fs::write(
        dir.join("c.toml"),
        "[model]\nimage_size = 32\n[data]\nroot = \"raw\"\nprocessed = \"out\"\n",
    )
    .unwrap();
    let c = Config::load(&dir.join("c.toml")).unwrap();
    preprocess::run(&c.data, 32, Options::default()).unwrap();
    ProcessedSet::open(&dir.join("out")).unwrap()
}

fn options(seed: u64) -> LoaderOptions {
    LoaderOptions {
        batch_size: 5,
        shuffle: true,
        augment: Some(Augment::paper()),
        seed,
        prefetch: 2,
    }
}

#[test]
fn subsets_partition_a_trial_and_validation_never_touches_test_instances() {
    let dir = tempfile::tempdir().unwrap();
    let set = processed(dir.path(), 4);
    for trial in 1..=10 {
        let train = set.subset(trial, Subset::Train, 1).unwrap();
        let val = set.subset(trial, Subset::Validation, 1).unwrap();
        let test = set.subset(trial, Subset::Test, 1).unwrap();
        assert_eq!(train.len() + val.len() + test.len(), set.samples.len());
        let inst = |ix: &[usize]| {
            ix.iter()
                .map(|&i| set.samples[i].instance.clone())
                .collect::<std::collections::BTreeSet<_>>()
        };
        assert!(inst(&val).is_disjoint(&inst(&test)));
        assert!(inst(&train).is_disjoint(&inst(&test)));
        // Four instances, one held out: three left, so validation is one whole instance per category.
        assert!(inst(&val).is_disjoint(&inst(&train)));
        assert_eq!(inst(&val).len(), 4);
    }
    // Two training instances per category: validation takes 10% of frames instead.
    let dir = tempfile::tempdir().unwrap();
    let set = processed(dir.path(), 3);
    let val = set.subset(1, Subset::Validation, 1).unwrap();
    assert_eq!(val.len(), 4, "one frame of eight per category");
    assert!(set.subset(11, Subset::Train, 1).is_err());
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec().unwrap()
}

#[test]
fn the_same_seed_gives_the_same_batches() {
    let dir = tempfile::tempdir().unwrap();
    let set = processed(dir.path(), 3);
    let device = backend::device(BackendKind::Flex);
    let train = set.subset(1, Subset::Train, 1).unwrap();
    let pass = |seed, epoch| -> Vec<(Vec<usize>, Vec<f32>)> {
        Loader::new(&set, &train, &options(seed), epoch, &device)
            .map(|b| {
                let b = b.unwrap();
                (b.indices, values(b.normals))
            })
            .collect()
    };
    let a = pass(9, 0);
    assert_eq!(a, pass(9, 0));
    assert_ne!(a, pass(9, 1), "another epoch reshuffles");
    assert_eq!(a.iter().map(|(i, _)| i.len()).sum::<usize>(), train.len());
}

#[test]
fn batches_feed_the_network() {
    let dir = tempfile::tempdir().unwrap();
    let set = processed(dir.path(), 3);
    let device = backend::device(BackendKind::Flex);
    let model = ModelConfig {
        projection_dim: 4,
        memory: 3,
        image_size: 32,
        ..ModelConfig::default()
    };
    let network = NetworkConfig::new(model, set.classes.len())
        .init(&device)
        .unwrap();
    let test = set.subset(1, Subset::Test, 1).unwrap();
    let opts = LoaderOptions {
        shuffle: false,
        augment: None,
        ..options(1)
    };
    let batch = Loader::new(&set, &test, &opts, 0, &device)
        .next()
        .unwrap()
        .unwrap();
    assert_eq!(batch.rgb.dims(), [5, 3, 32, 32]);
    let logits = network.forward(batch.rgb, batch.normals);
    assert_eq!(logits.dims(), [5, 4]);
    assert!(values(logits).iter().all(|v| v.is_finite()));
    assert_eq!(values(batch.labels.float()).len(), 5);
}
