//! What survives between epochs and across `--resume`: a stage's state file, the parameter
//! identities the optimizer state is keyed by, and the seeds that make a resumed run draw what
//! an uninterrupted one would.

use std::path::Path;

use anyhow::{Context, Result, bail};
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

use super::config::FusionInit;
use crate::data::processed::Validation;
use crate::runs::{EpochMetrics, Stage};

/// Where a stage stands, committed after each epoch (the file names it points to are written
/// first, so the state never refers to a half-written file).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StageState {
    pub epochs_done: usize,
    /// The best validation accuracy so far; none without validation.
    pub best_validation: Option<f64>,
    /// How the validation subset was chosen.
    #[serde(default)]
    pub validation: Validation,
    /// Where a fusion stage started its streams (none for the single-stream stages, and in
    /// states written before the setting existed, which started them from the stage
    /// checkpoints).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fusion_init: Option<FusionInit>,
    pub history: Vec<EpochMetrics>,
    /// Weights and optimizer state after the last finished epoch (file names in the stage folder).
    pub weights: Option<String>,
    pub optimizer: Option<String>,
    /// Parameter identities of the model the optimizer state belongs to.
    pub param_ids: Vec<u64>,
    pub finished: bool,
    /// Each multi-start initialisation's score after its first epoch: its validation accuracy,
    /// or without validation its negated training loss.
    #[serde(default)]
    pub starts: Vec<f64>,
    /// The epoch under way, where a step checkpoint was saved in it since the last finished
    /// epoch: `--resume` continues from there.
    #[serde(default)]
    pub within: Option<StepPoint>,
    /// The multi-start of the first epoch, while it is under way: the starts finished so far.
    #[serde(default)]
    pub starting: Option<Starting>,
}

/// A step checkpoint: the epoch under way after `steps` of its training steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StepPoint {
    /// The multi-start initialisation being trained (0 outside a multi-start).
    #[serde(default)]
    pub start: usize,
    /// The epoch (0-based) and the steps of it taken.
    pub epoch: usize,
    pub steps: usize,
    /// The model and optimizer state after those steps (file names in the stage folder).
    pub weights: String,
    pub optimizer: String,
    /// Parameter identities of that model.
    pub param_ids: Vec<u64>,
    /// The epoch's figures so far: the summed loss, right answers and pairs seen, and the
    /// seconds of training they took.
    pub loss_sum: f64,
    pub correct: usize,
    pub seen: usize,
    pub seconds: f64,
}

pub(super) fn read_state(path: &Path) -> Result<StageState> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    serde_json::from_str(&text)
        .with_context(|| format!("{} is not a training state", path.display()))
}

/// The starts of a multi-start that have trained their epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Starting {
    /// Each one's score after its epoch (validation accuracy, or the negated training loss).
    pub scores: Vec<f64>,
    /// The best of them so far.
    pub best: SavedStart,
}

/// A finished start, as a resume takes it up: its model and optimizer (file names in the stage
/// folder) and its epoch's figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SavedStart {
    pub weights: String,
    pub optimizer: String,
    pub param_ids: Vec<u64>,
    pub loss: f64,
    pub accuracy: f64,
    pub pairs_per_s: f64,
    pub validation: Option<f64>,
    /// Missing from states written before it was measured.
    #[serde(default)]
    pub validation_loss: Option<f64>,
}

/// The generator seed of a stage's epoch: a function of the epoch alone, so a resumed run draws
/// what an uninterrupted one would.
pub(super) fn epoch_seed(seed: u64, stage: Stage, epoch: usize) -> u64 {
    seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ ((stage as u64) << 32) ^ epoch as u64
}

/// The generator seed of a training step (`step`, 0-based, of the epoch whose seed is
/// `epoch_seed`): the dropout masks of a step depend on where it is alone, so a run resumed from
/// a step checkpoint draws what an uninterrupted one would.
pub(super) fn step_seed(epoch_seed: u64, step: usize) -> u64 {
    // splitmix64's finaliser: neighbouring steps get unrelated seeds.
    let mut z = epoch_seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator seed that initialises a stage's network: start `start` of a multi-start.
pub(super) fn init_seed(seed: u64, stage: Stage, start: usize) -> u64 {
    seed.wrapping_add(stage as u64)
        .wrapping_add((start as u64) << 40)
}

/// The identities of a module's trainable parameters, in visit order: optimizer state is keyed
/// by them. (Running statistics and frozen parameters have none.)
pub(super) fn param_ids<M: Module>(module: &M) -> Vec<u64> {
    struct Ids(Vec<u64>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if param.val().is_require_grad() {
                self.0.push(param.id.val());
            }
        }
    }
    let mut ids = Ids(Vec::new());
    module.visit(&mut ids);
    ids.0
}

/// Gives a module's parameters the identities `ids` (in visit order), so that a module rebuilt
/// from a checkpoint matches the optimizer state saved beside it.
pub(super) fn with_param_ids<M: Module>(module: M, ids: &[u64]) -> Result<M> {
    struct Assign<'a> {
        ids: &'a [u64],
        next: usize,
    }
    impl ModuleMapper for Assign<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (mut id, tensor, mapper) = param.consume();
            if tensor.is_require_grad() {
                id = self.ids.get(self.next).map_or(id, |&v| ParamId::from(v));
                self.next += 1;
            }
            Param::from_mapped_value(id, tensor, mapper)
        }
    }
    let count = param_ids(&module).len();
    if count != ids.len() {
        bail!(
            "the saved state has {} parameter identities for {count} parameters",
            ids.len()
        );
    }
    let mut assign = Assign { ids, next: 0 };
    Ok(module.map(&mut assign))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::checkpoint::{self, CheckpointInfo};
    use crate::model::{Modality, NetworkConfig, SingleStream};
    use crate::train::Trainable;
    use crate::train::step::tests::rgb_stream;

    #[test]
    fn a_module_refilled_from_a_checkpoint_gets_its_parameter_identities_back() {
        let (cfg, original, device, _draws) = rgb_stream();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.bpk");
        let info = CheckpointInfo {
            network: NetworkConfig::new(cfg.clone(), 3),
            classes: vec!["a".into(), "b".into(), "c".into()],
            preprocessing: None,
            provenance: None,
        };
        let network = original.valid().into_network(Modality::Rgb);
        checkpoint::save(&network, &info, &path).unwrap();
        let mut refilled = SingleStream::new(&cfg, 3, &device);
        checkpoint::fill(&mut refilled, &path).unwrap();
        let refilled = with_param_ids(refilled, &param_ids(&original)).unwrap();
        assert_eq!(param_ids(&refilled), param_ids(&original));
        assert!(refilled.classifier.weight.val().is_require_grad());
        assert!(with_param_ids(refilled, &[1, 2]).is_err());
    }
}
