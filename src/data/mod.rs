//! Data in: image reading and the network's input convention.

pub mod image;
