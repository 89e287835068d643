//! The reader `[data] format` picks.

use anyhow::Result;

use super::config::{DataConfig, DataFormat};
use super::dataset::Dataset;
use super::{lists, wrgbd};

/// Reads the dataset `data` describes.
pub fn read(data: &DataConfig) -> Result<Dataset> {
    match data.format {
        DataFormat::Wrgbd => wrgbd::read(data),
        DataFormat::Ocid => lists::read_ocid(data),
        DataFormat::List => lists::read_list(data),
    }
}
